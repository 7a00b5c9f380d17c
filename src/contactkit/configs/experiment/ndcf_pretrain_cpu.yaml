# @package _global_
# Stage 1 of the CPU preset: O alone on the nominal samples (4.3.2 (1)).
# Equivalent to experiment=ndcf_cpu stage=pretrain with these step settings;
# it writes runs/ndcf/ndcf_cpu_pretrain, where stage=train looks for it.
experiment_name: ndcf_cpu
stage: pretrain
model:
  family: ndcf
  n_nominal: 2000
batch_size: 4
optim:
  lr: 1.0e-3
trainer:
  max_epochs: 30
eval_after_fit: false
