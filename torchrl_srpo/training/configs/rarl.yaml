# Defaults of recipes/rarl.py (RARL: PPO protagonist vs PPO adversary, in alternation). Every
# key is documented in torchrl_srpo/training/config.py (RARLTrainConfig, RARLConfig); override
# any of them on the command line.
#
# ACC: the adversary adds up to 1 m/s^2 to the lead's acceleration (the lead's own controller
# uses up to 1 m/s^2, so it can at most double the lead's braking or acceleration). One PPO
# iteration per turn (64 sub-envs x 200 steps = 12,800 frames): the protagonist gets half of
# the 1M frames, the adversary the other half. PPO as in recipes/ppo.py (lr, clip, GAE, the
# networks) but for the update's size: 4 epochs of 2,048-frame minibatches over the 12,800-frame
# batch (recipes/ppo.py: 10 epochs of 256 over 16 x 200 = 3,200 frames).
recipe: rarl
seed: 0
compile: false  # true: torch.compile the PPO loss (15-40 s to compile: pays off only in long runs)
env:
  name: acc
  num_envs: 64
collector:
  total_frames: 1_000_000
ppo:
  lr: 3.0e-4
  epochs: 4
  minibatch_size: 2048
rarl:
  disturbance_scale: 1.0
  protagonist_iterations: 1
  adversary_iterations: 1
  eval_episodes: 64
srpo:
  enabled: false
eval:
  curve_interval: 80_000  # about 12 points of the evaluated learning curve over the budget
