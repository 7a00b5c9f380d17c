# @package _global_
# The CPU preset of docs/results/ndcf.md (thesis ch. IV on a 2-core machine):
# at most 200 presses, 4 trials x (1000 off-surface + 500 surface) = 6k query
# points per step; the thesis architecture and loss weights, a larger learning
# rate than the thesis's 1e-4 (fewer steps here). Pretrain first:
#   contactkit train fit model=ndcf experiment=ndcf_cpu stage=pretrain data=DIR
#   contactkit train fit model=ndcf experiment=ndcf_cpu stage=train data=DIR
#   contactkit train fit model=ndcf experiment=ndcf_cpu stage=contact data=DIR   # optional; tried, not adopted
#   contactkit train select run=RUN_DIR data=DIR metric=patch_cd_mm2   # training length on val
experiment_name: ndcf_cpu
model:
  family: ndcf
  n_query: 1000
  n_surface: 500
  n_nominal: 1000
  code_lr: 5.0e-3       # few epochs here: the codes need larger steps than the networks
  normalize_wrench: true  # E reads the wrench standardised by stats.json (torques ~1e-3 N·m beside ~1 N);
                          # picked on the val presses over the raw wrench (docs/results/ndcf.md)
  contact_partial: 512    # stage=contact: codes inferred from 512 partial points (half the time of 1024)
  contact_band: 0.0       # stage=contact: no band; 1.5 mm scored worse on the val presses (docs/results/ndcf.md)
batch_size: 4
optim:
  lr: 5.0e-4
trainer:
  max_epochs: 40
  log_every_n_steps: 20
eval:                  # contactkit.train.ndcf.InferenceConfig + evaluation picks
  n_partial: 1024
  resolution: 64
  all_rotations: false
  select_eps: [0.1, 0.2, 0.3, 0.5]   # epsilon of Eq. 4.2 picked on the val presses (4.5.3)
snapshot_minutes: 5    # weights every 5 min, for `contactkit train select` on the val presses
