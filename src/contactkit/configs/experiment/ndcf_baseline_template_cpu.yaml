# @package _global_
# A stronger variant of the 4.5.1 baseline (not in the thesis): its decoders
# output offsets from points on the nominal cube and on its contact face, so an
# untrained model already outputs the undeformed sponge and training only learns
# the deformation. Same data, budget and augmentation as ndcf_baseline_cpu.
#   contactkit train fit model=ndcf_baseline experiment=ndcf_baseline_template_cpu data=DIR
defaults:
  - ndcf_baseline_cpu
  - _self_
experiment_name: ndcf_baseline_template_cpu
model:
  template: true
