# @package _global_
# The thesis's schedule (4.4.2, 4.5.3) for a GPU: 3000 presses (rotations
# included), 40k off-surface + 20k surface points per trial, Adam 1e-4, 200 epochs.
#   contactkit train fit model=ndcf experiment=ndcf_thesis trainer=gpu stage=pretrain data=DIR optim.lr=1e-5
#   contactkit train fit model=ndcf experiment=ndcf_thesis trainer=gpu stage=train data=DIR
experiment_name: ndcf_thesis
model:
  family: ndcf
  n_query: 40000
  n_surface: 20000
  n_nominal: 10000
batch_size: 8
optim:
  lr: 1.0e-4
trainer:
  max_epochs: 200
eval:
  n_partial: 1024
  resolution: 64
