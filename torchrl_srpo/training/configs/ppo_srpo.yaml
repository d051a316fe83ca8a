# Defaults of recipes/ppo_srpo.py (the main job). Every key is documented in
# torchrl_srpo/training/config.py (PPOTrainConfig); override any of them on the command line.
recipe: ppo_srpo
seed: 0
compile: false  # true: torch.compile the PPO loss (15-40 s to compile: pays off only in long runs)
env:
  name: acc
  num_envs: 16
collector:
  total_frames: 300_000
ppo:
  lr: 3.0e-4
  epochs: 10
  minibatch_size: 256
srpo:
  enabled: true
  # lambda = 10 in units of the reference's return dispersion sigma_J: the shaping is then about
  # 6 % (ACC) and 11 % (highway) of the per-step advantage. At 150k frames on ACC it beat PPO on
  # 10 seeds and again on 5 fresh ones, and on highway on 10 seeds; at the ACC study's 300k frames
  # it does not (docs/results.md). The paper's lambda = 1 in reward units (srpo.lam=1
  # srpo.lam_units=reward) is 0.04 % of it on ACC and cannot be told from PPO.
  lam: 10.0
  lam_units: sigma
  credit: rank
  # Clip lambda g w to this multiple of the running mean |advantage| (paper note iii; SAC has no
  # advantage: the running per-step reward scale). null = off.
  max_shaping_advantage_multiple: null
  reference_mode: hard
  update_interval: 5
