# @package _global_
# Thesis 3.4.3, "full" variant, on a contact_dynamics dataset.
experiment_name: cd_full
model:
  family: contact_dynamics
  variant: full
