# Gymnasium default of SRPO's strength in recipe ppo_srpo (merged over configs/gym/ppo.yaml).
# lambda = 1 sigma_J: on a task we have not measured, lambda in reward units means nothing (a Hopper
# step earns about 1-3, a Pendulum step -16..0), while in sigma_J units a trajectory's total shaping
# is about lambda (G - J_ref) whatever the reward's scale (the paper's scale-invariance, made
# explicit). 1 sigma_J sits between the strengths measured on our two tasks (ACC: no strength of
# 0.1 / 1 / 10 beat PPO; highway's default is 10 sigma_J), and keeps the per-step shaping well
# above SRPO's "tiny shaping" warning (1 % of the mean |r|, torchrl_srpo/modules/srpo.py), which a
# reward-unit lambda of 1 can fall under on a task whose returns are in the thousands. It is a
# choice, not a measurement: the MuJoCo benchmark (docs/benchmarks.md) is what tests it.
srpo:
  enabled: true
  lam: 1.0
  lam_units: sigma
