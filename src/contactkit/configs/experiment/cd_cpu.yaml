# @package _global_
# The CPU preset of docs/results/contact_dynamics.md (thesis 3.4.3 on a 2-core
# machine): the A.1 architecture with narrower PointNet layers (32-64-128
# instead of 64-128-256) on 256-point clouds, Adam 1e-3, 12 epochs.
# Combine with a variant: experiment=cd_cpu model.variant=no_offset
experiment_name: cd_cpu
model:
  family: contact_dynamics
  pointnet_widths: [32, 64, 128]
  n_points: 256
batch_size: 32
optim:
  lr: 1.0e-3
trainer:
  max_epochs: 12
