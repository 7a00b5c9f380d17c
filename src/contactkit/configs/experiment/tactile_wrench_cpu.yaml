# @package _global_
# The CPU preset of the grasp wrench CNN and contact flag (thesis 6.3.1 scaled to a 2-core machine): the
# displacement preset's network on every tactile_grasp sample (about 2200 from the same 300 episodes, about
# 880 in train: depth, displace and poke frames, with and without extrinsic contact); Σ and ε of the contact
# flag are chosen on val at every validation epoch.
# Budget: 20 minutes of training (trainer.max_time); the three tactile presets together take <= 60 min.
experiment_name: tactile_wrench_cpu
model:
  family: tactile_wrench
  target: wrench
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
