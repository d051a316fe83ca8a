# Gymnasium defaults of the PPO recipes (ppo_srpo, ppo), merged over their YAML when the command line
# names env.name=gym (the command line still overrides them), e.g.
#   python recipes/ppo_srpo.py env.name=gym env.gym.id=Hopper-v5
# They are the MuJoCo hyper-parameters of CleanRL's ppo_continuous_action.py (its defaults, the ones
# behind its published 1M-step MuJoCo returns), which torchrl's sota-implementations/ppo/config_mujoco.yaml
# shares except where noted:
#   1 env, 2048 steps per batch, 10 epochs, minibatches of 64 (CleanRL: 32 minibatches of 2048; torchrl: 64),
#   lr 3e-4 falling linearly to 0 over the run (CleanRL's anneal_lr; ppo.lr_schedule), Adam eps 1e-5,
#   gamma 0.99, GAE lambda 0.95, clip 0.2 on the ratio and on the value update (CleanRL's clip_vloss),
#   no entropy bonus, critic loss 0.25 x squared error (CleanRL's vf_coef 0.5 x 0.5 MSE; torchrl's
#   critic_coef 0.25 with an l2 loss), gradient norm 0.5, 64x64 tanh MLPs with CleanRL's orthogonal
#   init, a Gaussian actor with a learned state-independent std starting at 1 whose sample the env
#   clips into the action bounds (CleanRL's ClipAction), advantages normalised per minibatch, 1M frames.
# Observations: running mean/variance normalisation clipped at +-10 (CleanRL's NormalizeObservation
# + clip, torchrl's VecNorm + ClipTransform), kept in the networks (env.observation_encoder=auto ->
# running_norm), saved in the checkpoint with them; its statistics are updated from each batch
# after the batch's update.
# Rewards: the reward the loss sees is divided by a running standard deviation of the discounted
# return and clipped at +-10 (CleanRL's NormalizeReward + clip; ppo.reward_scaling). The env's reward,
# SRPO's score and the returns we log and evaluate stay in the task's units.
# Where we still differ from CleanRL (stated, not hidden): the observation and return statistics
# are updated once per batch (CleanRL: every step), every batch starts from freshly reset envs
# (CleanRL carries episodes across batches), and a trajectory cut by the batch end bootstraps from
# the critic, a time limit too (GAE reads "terminated", not "truncated"; CleanRL stops at both).
env:
  name: gym
  num_envs: 1
  gym:
    id: Hopper-v5
collector:
  total_frames: 1_000_000
  rollout_steps: 2048
ppo:
  lr: 3.0e-4
  epochs: 10
  minibatch_size: 64
  gamma: 0.99
  gae_lambda: 0.95
  clip_epsilon: 0.2
  entropy_coef: 0.0
  critic_coef: 0.25
  max_grad_norm: 0.5
  hidden_sizes: [64, 64]
  init_log_std: 0.0
  init: orthogonal
  adam_eps: 1.0e-5
  critic_loss: l2
  clip_value: true
  action_distribution: clipped_normal
  lr_schedule: linear
  reward_scaling: true
  reward_clip: 10.0
eval:
  episodes: 10  # deterministic episodes, seeds 10_000 + seed, 10_001 + seed, ... (fresh: training uses seed + iteration)
  oracle_episodes: 0  # no oracle outside ACC
  curve_interval: 50_000  # 20 points of the evaluated learning curve over 1M frames
  curve_episodes: 10
