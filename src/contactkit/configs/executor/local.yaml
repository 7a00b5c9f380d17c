# @package _global_
# How a pipeline job runs (every job config's defaults list picks one; executor=ray on the command line
# picks the other). Left out of manifest provenance: the same inputs give the same shards on either.
executor: local       # local (process pool, no services) | ray (one task per episode)
workers: null         # local: processes at a time, one per unit (null = one per core; 0 = inline in the driver, for tests and debugging only)
worker_memory_mb: null  # local: MiB a worker may allocate (null = 3/4 of RAM / workers); past it its unit fails alone
strict: false         # exit non-zero if any episode is quarantined
retry_quarantined: false   # run units quarantined for bad input again, though their input is unchanged
ray:
  address: auto       # auto | HOST:PORT | local (start an embedded Ray)
  num_cpus_per_task: 1
  max_retries: 2
