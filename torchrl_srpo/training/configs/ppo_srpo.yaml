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
  # The paper's lambda = 1 in reward units on ACC. At this budget no strength tried beats PPO on
  # ACC (lambda = 0.1 / 1 / 10 in reward and in sigma_J units, 5 seeds; the best, 0.1 sigma_J,
  # did not replicate on 5 fresh seeds), and lambda >= 1 sigma_J collides more on some seeds
  # (docs/results.md, "Choosing SRPO's default strength"). On highway the
  # default is lambda = 10 sigma_J (configs/highway/ppo_srpo.yaml).
  lam: 1.0
  lam_units: reward
  credit: rank
  # Clip lambda g w to this multiple of the running mean |advantage| (paper note iii; SAC has no
  # advantage: the running per-step reward scale). null = off.
  max_shaping_advantage_multiple: null
  reference_mode: hard
  update_interval: 5
