# highway-v0 defaults of the SAC recipes (sac_srpo, sac), merged over their YAML when the command
# line names env.name=highway. Measured by `python recipes/study.py highway_recipe`.
env:
  num_envs: 64  # 2,560 frames per iteration
  highway:
    reward:
      normalize: true  # highway-env's convention: a surviving step earns >= 0, a crash 0
collector:
  total_frames: 60_000  # SAC's returns settle by about 50k frames (each frame costs ~5x PPO's)
eval:
  curve_interval: 5_000  # about 12 points of the evaluated learning curve (batched env) over the budget
  episodes: 4  # highway-env episodes per test env (nominal, adversarial) after training: highway-env steps one scene at a time
