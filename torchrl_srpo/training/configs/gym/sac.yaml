# Gymnasium defaults of the SAC recipes (sac_srpo, sac), merged over their YAML when the command line
# names env.name=gym. They follow CleanRL's sac_continuous_action.py MuJoCo defaults: 1 env, one
# gradient step of 256 transitions per env step, a 1M-transition buffer, 5,000 frames before the
# first update, tau 0.005, gamma 0.99, 256x256 ReLU MLPs, a learned temperature. Our SAC has one
# learning rate for actor, critics and temperature: 1e-3 (CleanRL's critic rate; its actor's is
# 3e-4). Observations are not normalised (CleanRL's SAC does not; running_norm is refused with SAC,
# whose target critics would keep stale statistics).
env:
  name: gym
  num_envs: 1
  observation_encoder: none
  gym:
    id: Hopper-v5
collector:
  total_frames: 1_000_000
sac:
  gamma: 0.99
  lr: 1.0e-3
  batch_size: 256
  buffer_size: 1_000_000
  utd_ratio: 1.0
  warmup_frames: 5_000
  tau: 0.005
  hidden_sizes: [256, 256]
eval:
  episodes: 10
  oracle_episodes: 0
  curve_interval: 50_000
  curve_episodes: 10
