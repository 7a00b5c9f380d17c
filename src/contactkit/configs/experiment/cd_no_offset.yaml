# @package _global_
# Thesis 3.4.3, "no_offset" variant, on a contact_dynamics dataset.
experiment_name: cd_no_offset
model:
  family: contact_dynamics
  variant: no_offset
