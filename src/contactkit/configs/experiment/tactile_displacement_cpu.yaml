# @package _global_
# The CPU preset of the in-hand displacement CNN (thesis 6.3.1 scaled to a 2-core machine): four stride-2
# blocks of 16-64 channels on both sensors' 160x120 images and references, Adam 1e-3 with a cosine decay.
# Data (assumed): the same 300 episodes as tactile_depth_cpu through the tacgraph job; δ is labelled on the
# fixture-held frames: 100 displace episodes x (1 + 6 deltas) + 100 depth episodes x 4 grasps = 1100
# samples with δ (of about 2200 tactile_grasp samples, pokes included), about 440 of them in train (half the
# episodes hold a held-out object).
# Budget: 20 minutes of training (trainer.max_time); the three tactile presets together take <= 60 min.
experiment_name: tactile_displacement_cpu
model:
  family: tactile_displacement
  target: delta
  image_size: [160, 120]
  channels: [16, 32, 64, 64]
batch_size: 32
cache_samples: true
optim:
  lr: 1.0e-3
  schedule: cosine
trainer:
  max_epochs: 40
  max_time: "00:00:20:00"
