# @package _global_
# Thesis ch. IV (NDCF): FEM presses → episode store → ndcf labels → ndcf shards (docs/ndcf.md).
#   contactkit sim press --out RAW --episodes 200 --terrain all --seed 0
#   contactkit pipeline run ndcf raw=RAW out=OUT [samples.rotations=4] [samples.mirror=true]
defaults:
  - /executor: local   # executor=ray: configs/executor/ray.yaml
  - _self_
  - /split@samples.split: by_episode

job: ndcf
raw: ???
out: ???

stages: [ingest, ndcf_label, samples, pack_ndcf]

ingest: {}

ndcf_label:
  after: ingest
  params:                     # NdcfLabelConfig fields (contactkit.pipeline.ndcf_stages)
    n_query: 40000            # 4.4.3.1: 40k off-surface query points …
    uniform_fraction: 0.5     # … half uniform in the padded box, half near the surface
    near_sigmas: [0.001, 0.004]
    pad: 0.01
    n_surface: 20000          # 20k surface points with normals and contact labels
    contact_threshold: 0.0005 # band label: in contact within 0.5 mm of the terrain
    contact: band             # the label the models train on: band | drake (both are stored)
    drake_tolerance: 0.0002   # drake label: within 0.2 mm of Drake's contact polygons
    drake_positives: 500      # contact: drake adds this many surface points on Drake's contact polygons
    n_nominal: 20000          # nominal SDF samples for pretraining O
    cameras: 8                # 8 virtual depth cameras around the wrist
    camera_radius: 0.12
    camera_z: 0.0
    camera_size: [64, 48]
    camera_fov_deg: 45.0
    seed: 0

samples:
  kind: ndcf
  after: [ingest, ndcf_label]
  rotations: 1                # 1 | 2 | 4 copies rotated about z_E (each its own trial)
  mirror: false               # true: each copy also mirrored (x -> -x in E): twice the trials (ours)
  min_contact_area: 1.0e-5    # presses with less contact area are pruned (m^2)
  # split: configs/split/by_episode.yaml (defaults list above)

pack_ndcf:
  kind: ndcf
  after: samples
  split: ${samples.split}
  max_samples_per_shard: 200
  max_shard_bytes: 268435456
