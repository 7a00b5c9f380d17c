# contactkit train fit model=<family> data=DIR trainer=<preset> [experiment=<name>] [key=value …]
defaults:
  - model: contact_dynamics
  - trainer: cpu
  - logger: default
  - _self_
  - optional experiment: null

data: ???              # a shard dataset directory: <out>/datasets/<kind>
run_dir: null          # default: a new runs/<family>/<experiment_name or variant>/<date>_<time>, linked as latest
experiment_name: null
seed: 0
batch_size: 64
num_workers: 0
cache_samples: false   # keep decoded samples in memory after the first epoch: the same batches, faster epochs
resume: null           # last (the preset's latest run, or run_dir's) or a checkpoint file under the run; never a URL
ckpt_path: null        # Lightning's name for resume
eval_after_fit: true
snapshot_minutes: null  # keep the weights every N minutes of training in run_dir/snapshots/ (all of them)
eval_split: test
stage: train           # families trained in stages read it (ndcf: pretrain | train | contact); others ignore it
optim:
  lr: 1.0e-3
  weight_decay: 0.0
  optimizer: adam      # adam (weight_decay is an L2 term) | adamw (decoupled decay); families that read it
  ema_decay: null      # e.g. 0.999: validate, select and save an exponential moving average of the weights
  schedule: none       # none | cosine (to 1 % of lr over trainer.max_epochs; families that read it)
