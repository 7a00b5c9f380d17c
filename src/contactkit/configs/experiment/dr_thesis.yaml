# @package _global_
# The thesis's size (5.4.1-5.4.2) for a GPU or a Ray cluster: 5000 push + 5000 pivot episodes per shape
# (30,000 trajectories, about 263k in-contact transitions), the A.1-sized model with the full PointNets
# (64-128-256), 50 epochs.
#   contactkit sim push --out RAW --episodes 30000 --shape all --primitive all --executor ray
#   contactkit pipeline run deformable_rigid raw=RAW out=OUT executor=ray
#   contactkit train fit model=deformable_rigid experiment=dr_thesis trainer=gpu data=OUT/datasets/deformable_rigid
# Combine with a variant: experiment=dr_thesis model.env=mlp
experiment_name: dr_thesis
model:
  family: deformable_rigid
  pointnet_widths: [64, 128, 256]
batch_size: 64
optim:
  lr: 1.0e-3
  schedule: cosine
trainer:
  max_epochs: 50
