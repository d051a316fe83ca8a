# highway-v0 defaults of the ppo_srpo recipe, merged over ppo_srpo.yaml and highway/ppo.yaml when
# the command line names env.name=highway (the command line still overrides them).
srpo:
  # lambda = 10 in units of the reference's return dispersion sigma_J (shaping about 11 % of the
  # per-step advantage): better than PPO at 10 seeds, judged on highway-env (return +0.3 to +0.4,
  # velocity violation -0.8 m/s, no crash); the paper's lambda = 1 in reward units (1 % of |A|)
  # cannot be told from PPO there (docs/results.md, "Choosing SRPO's default strength").
  lam: 10.0
  lam_units: sigma
