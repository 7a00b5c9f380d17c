# @package _global_
# The CPU preset of the chapter V family (thesis 5.4.2 scaled to a 2-core machine): A.1-sized model with
# narrower PointNet layers (32-64-128) on the 128-point clouds, Adam 1e-3 with a cosine decay.
# Data: 3 shapes x (100 push + 100 pivot) = 600 episodes of
# `contactkit sim push --episodes 600 --shape all --primitive all` through the deformable_rigid job, and about
# 60 minutes of training (trainer.max_time). The default test suite runs this preset with tiny overrides
# (model widths of 8-16, one epoch) on three episodes: see docs/deformable-rigid.md, "Model family".
# Combine with a variant: experiment=dr_cpu model.env=mlp
experiment_name: dr_cpu
model:
  family: deformable_rigid
  pointnet_widths: [32, 64, 128]
batch_size: 32
cache_samples: true
optim:
  lr: 1.0e-3
  schedule: cosine
trainer:
  max_epochs: 50
  max_time: "00:01:00:00"
