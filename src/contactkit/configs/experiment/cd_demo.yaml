# @package _global_
# make demo: a small full model that trains in a minute or two on a CPU.
experiment_name: cd_demo
model:
  family: contact_dynamics
  variant: full
  pointnet_widths: [32, 64, 128]
batch_size: 32
trainer:
  max_epochs: 4
