# Gymnasium default of SRPO's strength in recipe sac_srpo: lambda = 1 sigma_J, for the reasons given
# in configs/gym/ppo_srpo.yaml (a scale-free strength for a task whose reward scale we do not know).
srpo:
  enabled: true
  lam: 1.0
  lam_units: sigma
