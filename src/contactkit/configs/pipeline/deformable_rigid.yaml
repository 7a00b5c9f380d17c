# @package _global_
# Thesis ch. V (deformable tool, rigid block): fem_push episodes → episode store → dr labels →
# deformable_rigid shards (docs/deformable-rigid.md).
#   contactkit pipeline run deformable_rigid raw=RAW out=OUT [+samples.split.holdout.test_unseen=[pentagon]]
defaults:
  - /executor: local   # executor=ray: configs/executor/ray.yaml
  - _self_

job: deformable_rigid
raw: ???
out: ???

stages: [ingest, dr_label, samples, pack]

ingest: {}

dr_label:
  after: ingest
  params:                     # DrLabelConfig fields (contactkit.pipeline.dr_stages)
    table_margin: 0.00025     # a vertex touches the table within contact_sphere_radius + 0.25 mm of it
    camera_dirs_W: [[0.0, -1.0, 0.6], [-0.8, -1.0, 0.4]]   # 1-2 virtual depth cameras following the sponge
    camera_distance: 0.3
    camera_size: [96, 72]
    camera_fov_deg: 30.0

samples:
  kind: deformable_rigid
  after: [ingest, dr_label]
  horizon: 4                  # 5.4.2: windows of T+1 = 5 in-contact steps
  n_points: 512
  max_vertices: 16            # |V| padded by repeating vertex 0 (a pentagonal prism has 10)
  window_stride: 1
  min_points: 16
  seed: 0
  split:
    by: episode_id            # episodes hashed 80/10/10 …
    fractions: {train: 0.8, val: 0.1, test: 0.1}
    holdout_by: shape         # … and a block shape may be kept apart: holdout: {test_unseen: [pentagon]}
    holdout: {}
    seed: 0

pack:
  kind: ${samples.kind}
  after: samples
  split: ${samples.split}
  max_samples_per_shard: 1000
  max_shard_bytes: 268435456
