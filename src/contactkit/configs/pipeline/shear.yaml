# @package _global_
# Thesis ch. VII (TaVLA): tactile episodes → shear fields → per-task p95 → annotated views → shear shards.
#   contactkit sim gelsight --out RAW --episodes 8 --seed 0
#   contactkit pipeline run shear raw=RAW out=OUT [shear.params.method=dis]
#   contactkit datasets export-lerobot OUT/datasets/shear LEROBOT_DIR
defaults:
  - /executor: local   # executor=ray: configs/executor/ray.yaml
  - _self_
  - /split@annotate.split: by_episode

job: shear
raw: ???
out: ???

# The shear stages live in contactkit.pipeline.shear_stages, outside stages.py; importing this
# module (its old path, which imports it) registers them. The job config is recorded in
# manifest.json's provenance: naming shear_stages here would change every shear manifest's bytes.
stages: [ingest, shear@left, shear@right, shear_p95, annotate, pack_shear]

ingest:
  image_batch_mb: 64

# Shared by both sensors' shear stages (override shear.params.method=dis etc.).
shear:
  after: ingest
  params:
    grid: [13, 18]          # H_S x W_S: pooled rows x cols
    method: farneback       # farneback (thesis) | dis (fast)
    farneback: [0.5, 3, 15, 3, 5, 1.2, 0]
    dis_preset: fast
    reset_on_grasp_change: true
shear@left:
  side: left
  after: ${shear.after}
  params: ${shear.params}
shear@right:
  side: right
  after: ${shear.after}
  params: ${shear.params}

shear_p95:
  after: [shear@left, shear@right]
  split: ${annotate.split}
  quantile: 0.95
  train_split: train
  min_px: 0.05

annotate:
  kind: shear
  after: [ingest, shear@left, shear@right]
  p95_from: shear_p95
  cameras: {scene: scene, wrist: wrist}   # view slot -> camera name in episode.yaml
  reference: scene                        # the slot whose frames are the steps
  image_tolerance_ms: 50
  tactile_tolerance_ms: 80
  annotate: true                          # false: raw views (the no-tactile baseline)
  draw:
    arrow_length_m: 0.005   # the p95 shear draws 5 mm long on the gel plane
    clip_factor: 2.0        # longer vectors are clipped at 2 x p95
    thickness: 2
    tip_length: 0.0         # 0: plain lines
    colormap: turbo
  # split: configs/split/by_episode.yaml (defaults list above)

pack_shear:
  kind: shear
  after: annotate
  split: ${annotate.split}
  max_samples_per_shard: 1000
  max_shard_bytes: 268435456
