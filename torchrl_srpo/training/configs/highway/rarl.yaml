# highway-v0 defaults of recipes/rarl.py, merged over its YAML when the command line names
# env.name=highway: the PPO recipes' highway setup for both players.
env:
  num_envs: 64
  highway:
    reward:
      normalize: true  # highway-env's convention: a surviving step earns >= 0, a crash 0
collector:
  total_frames: 150_000  # as the PPO recipes' (the protagonist trains on half of the iterations)
ppo:
  epochs: 10  # recipes/ppo.py's update (rarl.yaml's 4 x 2048 is sized for ACC's 12,800-frame batches)
  minibatch_size: 256
  init_log_std: -1.5
rarl:
  disturbance_scale: 0.2  # added to the ego's [-1, 1] action: a fifth of its range (1.0 would override it)
eval:
  curve_interval: 12_500  # about 12 points of the evaluated learning curve (batched env) over the budget
  episodes: 4  # highway-env episodes per test env (nominal, adversarial) after training: highway-env steps one scene at a time
