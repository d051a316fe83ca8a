recipe: rarl
seed: 8
device: cpu
num_threads: 1
compile: false
resume: null
print_config: false
env:
  name: acc
  num_envs: 64
  observation_encoder: auto
  acc:
    dt: 0.1
    horizon: 200
    friction: 0.5
    perception: 1.0
    lead_noise_variance: 0.0
    lead_gain: 0.5
    lead_desired_speed: 5.0
    lead_control_limit: 1.0
    max_drive_acceleration: 3.0
    max_brake_deceleration: 8.0
    drive_axle_load_share: 0.6
    brake_load_share: 1.0
    rolling_resistance: 0.015
    drag_coefficient: 0.0003
    gap_noise_std: 0.25
    gap_noise_relative: 0.025
    lead_speed_noise_std: 0.25
    init_gap_min: 10.0
    init_gap_max: 40.0
    init_speed_min: 2.0
    init_speed_max: 12.0
    init_lead_speed_min: 2.0
    init_lead_speed_max: 8.0
    safe_distance: 10.0
    min_speed: 5.0
    max_speed: 10.0
    efficiency_weight: 0.5
    comfort_weight: 0.3
    collision_penalty: 0.0
    normalize_observation: true
    obs_gap_center: 15.0
    obs_gap_scale: 10.0
    obs_speed_center: 7.5
    obs_speed_scale: 5.0
    obs_acceleration_scale: 1.0
  highway:
    lanes_count: 4
    vehicles_count: 8
    vehicles_density: 1.0
    duration: 40
    simulation_frequency: 15
    policy_frequency: 1
    ego_spacing: 2.0
    acceleration_limit: 6.0
    steering_limit: 0.2
    observed_vehicles: 5
    observation_see_behind: true
    observation_normalize: false
    flatten_observation: true
    offroad_terminal: true
    reward:
      min_speed: 25.0
      max_speed: 30.0
      desired_time_headway: 2.0
      safe_distance: 30.0
      lane_change_cost: 0.5
      steering_cost: 5.0
      crash_penalty: 5.0
      survival_bonus: 2.0
      normalize: false
    adversary:
      vehicles_count: 20
      acceleration_noise_std: 2.0
      yaw_rate_noise_std: 0.2
      noise_resampling: frame
    backend: batched
collector:
  total_frames: 1000000
  rollout_steps: null
srpo:
  enabled: false
  lam: 1.0
  lam_units: reward
  lam_schedule: constant
  g_max: 2.0
  eps: 1.0e-08
  proxy: reward
  power: 1.0
  credit: rank
  max_shaping: null
  max_shaping_advantage_multiple: null
  advantage_scale_beta: 0.9
  reference_mode: hard
  update_interval: 5
  beta: 0.95
  sigma_beta: 0.9
  probe_episodes: 0
  probe_interval: null
eval:
  episodes: 64
  oracle_episodes: 64
  oracle_iterations: 200
  curve_interval: 80000
  curve_conditions:
  - nominal
  curve_episodes: 64
run:
  root: /work/studies/acc
  name: rarl-seed8
  checkpoint_interval: 10
  logger: csv
  progress: false
  label: null
ppo:
  gamma: 0.99
  gae_lambda: 0.95
  clip_epsilon: 0.2
  lr: 0.0003
  epochs: 4
  minibatch_size: 2048
  entropy_coef: 0.001
  critic_coef: 0.5
  max_grad_norm: 0.5
  hidden_sizes:
  - 64
  - 64
  init_log_std: -0.5
rarl:
  disturbance_scale: 1.0
  protagonist_iterations: 1
  adversary_iterations: 1
  adversary_init_log_std: -0.5
  eval_episodes: 64
