# highway-v0 defaults of the PPO recipes (ppo_srpo, ppo), merged over their YAML when the command
# line names env.name=highway (the command line still overrides them). What each key does for
# driving is measured by `python recipes/study.py highway_recipe` (docs/highway.md, "A recipe that drives").
env:
  num_envs: 64  # scenes of the batched env: 2,560 frames (64 episodes of 40 steps) per iteration
  highway:
    reward:
      normalize: true  # highway-env's convention: a surviving step earns >= 0, a crash 0 (the literal reward pays for crashing at once)
collector:
  total_frames: 150_000  # the returns have settled by about 100k frames at the initial spread below
ppo:
  init_log_std: -1.5  # a narrow initial action spread: the policy starts by driving straight
eval:
  curve_interval: 12_500  # about 12 points of the evaluated learning curve (batched env) over the budget
  episodes: 4  # highway-env episodes per test env (nominal, adversarial) after training: highway-env steps one scene at a time
