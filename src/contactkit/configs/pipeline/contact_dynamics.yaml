# @package _global_
# Thesis ch. III: spatula episodes → episode store → contact-line labels → contact_dynamics shards.
#   contactkit sim spatula --out RAW --episodes 40 --seed 0
#   contactkit pipeline run contact_dynamics raw=RAW out=OUT
defaults:
  - /executor: local   # executor=ray: configs/executor/ray.yaml
  - _self_

job: contact_dynamics
raw: ???
out: ???

stages: [ingest, label, samples, pack]

ingest:
  image_batch_mb: 64

label:
  labeler: contact_line
  after: ingest
  params:              # ContactLineConfig fields (docs/labelers.md)
    contact_from: both # a line in the scan and |F| over the threshold: a hovering blade reads no contact
    force_threshold: 0.25   # N: 5 sigma of the F/T noise; light grazes (0.3-1 N) count as contact
    refine_with_wrench: false  # true: the F/T's centre of pressure cuts a line the scan sees whole (labelers.md)

samples:
  kind: contact_dynamics
  after: [ingest, label]
  horizon: 3
  n_points: 512
  n_wrench_hist: 4
  window_stride: 1     # steps between window starts; 2 halves the windows of an episode (less overlap)
  camera: scene
  box_center_E: [0.0, 0.0, 0.2]
  box_extents: [0.35, 0.35, 0.3]
  occlusion: false     # 3.4.4 augmentation: ellipsoids + hidden point removal
  occlusion_copies: 1
  seed: 0
  split:
    by: episode_id     # episodes of the training tools hashed 80/10/10 …
    fractions: {train: 0.8, val: 0.1, test: 0.1}
    holdout_by: tool
    holdout: {test_unseen: [spatula_d]}   # … and the unseen tool kept apart
    seed: 0

pack:
  kind: ${samples.kind}
  after: samples
  split: ${samples.split}
  max_samples_per_shard: 1000
  max_shard_bytes: 268435456
