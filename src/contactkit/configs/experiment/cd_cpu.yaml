# @package _global_
# The CPU preset of docs/results/contact_dynamics.md (thesis 3.4.3 on a 2-core
# machine): the A.1 architecture with narrower PointNet layers (32-64-128
# instead of 64-128-256) on 256-point clouds, Adam 1e-3 with a cosine decay,
# 60 epochs. Departures from A.1 / 3.4.3, each measured on the val/test split
# (docs/results/contact_dynamics.md, "What changed the numbers"):
#   - resample_points: the shards keep 512 points per cloud (samples.n_points=512) and each training
#     batch encodes a fresh random 256 of them (eval: an evenly strided 256);
#   - cloud coordinates standardised by the dataset's stats (A.1 does not say);
#   - alpha = 10, rho = 1: the thesis weights balance SI-unit terms, and our
#     MSEs are on normalised values, where alpha = 100 drowns the contact BCE;
#   - table_height: each point's height above the cloud's dominant plane (the table) as a
#     4th PointNet channel, and the plane beside the pooled feature;
#   - table_state: that plane also travels in the state, moved into each step's frame by the
#     kinematics of the commanded action and the predicted offset (3.3.1's pose propagation);
#   - tool_keypoints (learned): 8 points in E predicted by an MLP on a PointNet embedding ride along,
#     fixed to the flange; the heads read their height above the carried plane, and a hinge
#     (clearance_weight) keeps the lowest one below the plane in contact and above it out of contact;
#   - clearance_label_weight: out of contact, the lowest keypoint's height is regressed onto the
#     labeler's scan clearance (the gap between the tool and the table), and the keypoints have their
#     own PointNet (keypoint_encoder: own) so that term leaves the latent's encoder alone.
# The documented data: 480 episodes, samples.n_points=512 and samples.window_stride=2 (a window every
# other step: about 9k windows of twice the scenes; scripts/results_contact_dynamics.py makes it).
# Combine with a variant: experiment=cd_cpu model.variant=no_offset
experiment_name: cd_cpu
model:
  family: contact_dynamics
  pointnet_widths: [32, 64, 128]
  n_points: 256
  resample_points: true
  normalize_points: true
  alpha: 10.0
  rho: 1.0
  table_height: true
  table_state: true
  tool_keypoints: 8
  keypoints_from: learned
  clearance_weight: 1.0
  clearance_label_weight: 1.0
  keypoint_encoder: own
batch_size: 32
cache_samples: true   # decoded samples stay in memory after epoch 1: the same batches, faster epochs
optim:
  lr: 1.0e-3
  schedule: cosine
trainer:
  max_epochs: 60
