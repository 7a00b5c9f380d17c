# @package _global_
# The 4.5.1 baseline on the CPU preset's data, for the same wall-clock budget as
# the NDCF training run (trainer.max_time), camera-subset augmentation on. Its
# decoders output absolute points, as the thesis's do (template: false); see
# experiment=ndcf_baseline_template_cpu for the stronger variant that decodes
# offsets from the nominal cube.
#   contactkit train fit model=ndcf_baseline experiment=ndcf_baseline_cpu data=DIR
#   contactkit train select run=RUN_DIR data=DIR metric=patch_cd_mm2     # training length on val
experiment_name: ndcf_baseline_cpu
model:
  family: ndcf_baseline
  template: false          # absolute coordinates (thesis 4.5.1)
  n_surface_out: 1024      # surface points decoded (2048 costs ~3x per step on this CPU)
  n_surface_target: 1024   # true surface points per trial per step
batch_size: 8
optim:
  lr: 1.0e-3
trainer:
  max_epochs: 1000
  max_time: "00:00:45:00"
snapshot_minutes: 5        # weights every 5 min, for `contactkit train select` on the val presses
