# @package _global_
# Thesis 3.4.3, "vision_only" variant, on a contact_dynamics dataset.
experiment_name: cd_vision_only
model:
  family: contact_dynamics
  variant: vision_only
