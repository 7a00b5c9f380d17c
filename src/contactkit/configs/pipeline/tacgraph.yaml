# @package _global_
# Thesis ch. VI (TacGraph): tactile grasp-and-poke episodes → episode store → tactile labels (6.4.2) →
# tactile_depth, tactile_grasp and tacgraph shards (docs/tactile.md, "Labels" and "Dataset kinds").
#   contactkit sim tactile --out RAW --episodes 300 --task all --objects all --seed 0
#   contactkit pipeline run tacgraph raw=RAW out=OUT
defaults:
  - /executor: local   # executor=ray: configs/executor/ray.yaml
  - /split@samples.split: by_episode
  - _self_

job: tacgraph
raw: ???
out: ???

stages: [ingest, tactile_label, samples@depth, pack@depth, samples@grasp, pack@grasp, samples@tacgraph,
         pack@tacgraph]

ingest:
  image_batch_mb: 64

tactile_label:
  after: ingest
  params:                        # TactileLabelConfig fields (contactkit.pipeline.tactile_stages)
    candidate_spacing_m: 0.001   # Eq. 6.12: the candidate grid on the environment surface, 1 mm
    candidate_min_normal_z: -0.5 # no candidates on faces facing down (the underside on the sensor)
    contact_force_n: 0.05        # extrinsic contact: the environment F/T's force over 0.05 N
    contact_threshold_m: 0.00001 # a tactile pixel is in contact over 10 µm of depth
    ray_back_m: 0.005
    stamp_tolerance_ms: 1.0      # GelSight frames and the environment F/T at the ee_pose stamps

# Shared by the three kinds' samples stages.
samples:
  after: [ingest, tactile_label]
  label: tactile
  split:                         # configs/split/by_episode.yaml: train objects' episodes hashed 80/10/10 …
    holdout_by: tool             # … and the held-out objects (Table 6.1's test set) kept apart
    holdout: {test_unseen: [slanted_rectangle, wrench, screwdriver]}

samples@depth:
  kind: tactile_depth
  after: ${samples.after}
  label: ${samples.label}
  tasks: [depth]                 # 6.4.2.1: random grasps of fixtures
  split: ${samples.split}
pack@depth:
  kind: ${samples@depth.kind}
  after: samples@depth
  split: ${samples.split}
  max_samples_per_shard: 1000
  max_shard_bytes: 268435456

samples@grasp:
  kind: tactile_grasp
  after: ${samples.after}
  label: ${samples.label}
  tasks: [depth, displace, poke] # δ from displace (6.4.2.2), w from every task's environment F/T (6.4.2.3)
  split: ${samples.split}
pack@grasp:
  kind: ${samples@grasp.kind}
  after: samples@grasp
  split: ${samples.split}
  max_samples_per_shard: 1000
  max_shard_bytes: 268435456

samples@tacgraph:
  kind: tacgraph
  after: ${samples.after}
  label: ${samples.label}
  tasks: [poke]                  # 6.5.2: grasp from a fixture, three angled pokes
  split: ${samples.split}
pack@tacgraph:
  kind: ${samples@tacgraph.kind}
  after: samples@tacgraph
  split: ${samples.split}
  max_samples_per_shard: 100
  max_shard_bytes: 268435456
