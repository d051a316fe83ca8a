# Defaults of recipes/sac.py (SAC baseline: the SAC+SRPO recipe with SRPO off). Every key is
# documented in torchrl_srpo/training/config.py (SACTrainConfig, SACConfig); override any of
# them on the command line.
#
# ACC budget: 16 sub-envs x 200 steps (one full episode each, so SRPO scores every
# trajectory) = 3,200 frames per iteration, 15 iterations. UTD 1/8 gradient steps per frame =
# 400 steps of 1024 transitions per iteration: each transition is sampled ~128 times (SAC's
# usual one step of 256 per env step: 256) with 1/8 of the gradient steps, which cost
# ~10-30 ms each on CPU whatever their batch (torchrl overhead). Returns plateau after ~35k
# frames.
recipe: sac
seed: 0
env:
  name: acc
  num_envs: 16
collector:
  total_frames: 48_000
sac:
  gamma: 0.99
  lr: 1.0e-3
  batch_size: 1024
  buffer_size: 200_000
  utd_ratio: 0.125
  warmup_frames: 3_200
  tau: 0.01
  alpha_init: 0.2
srpo:
  enabled: false
  lam: 1.0
  credit: rank
  reference_mode: hard
  update_interval: 5
eval:
  curve_interval: 4_000  # about 12 points of the evaluated learning curve over the budget
