# @package _global_
# The CPU preset of the tactile depth U-Net (thesis 6.3.1 scaled to a 2-core machine): 8-64 channels at
# 80x64 on tactile images rendered at 160x120, Adam 1e-3 with a cosine decay.
# Data (assumed): `contactkit sim tactile --out RAW --episodes 300 --task all --objects all --seed 0
#   generate_tactile.tactile.image_size=[160,120]` through the tacgraph job: 100 depth episodes x 4 grasps x
# 2 sensors = 800 tactile_depth samples; half the episodes draw a held-out object (test_unseen), so about
# 320 samples are in train (80 % of the train objects' episodes).
# Budget: 20 minutes of training (trainer.max_time); the three tactile presets together take <= 60 min.
experiment_name: tactile_depth_cpu
model:
  family: tactile_depth
  image_size: [160, 120]
  net_size: [80, 64]
  channels: [8, 16, 32, 64]
batch_size: 16
cache_samples: true
optim:
  lr: 1.0e-3
  schedule: cosine
trainer:
  max_epochs: 60
  max_time: "00:00:20:00"
