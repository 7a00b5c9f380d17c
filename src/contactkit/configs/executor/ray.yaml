# @package _global_
# A Ray cluster runs the job, one task per unit: executor=ray [ray.address=auto|HOST:PORT|local].
# The other settings are local.yaml's (workers and worker_memory_mb are the local executor's only).
defaults:
  - local
  - _self_

executor: ray
