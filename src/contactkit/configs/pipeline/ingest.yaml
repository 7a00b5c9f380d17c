# @package _global_
# The platform's first job: raw episodes → episode store → demo shards.
#   contactkit pipeline run ingest raw=DIR out=DIR [executor=ray ray.address=auto] [key=value …]
job: ingest
raw: ???              # folder of raw episode directories (docs/raw-format.md)
out: ???              # output root (docs/data-layout.md)
executor: local       # local (process pool, no services) | ray (one task per episode)
workers: null         # local: processes at a time, one per unit (null = one per core; 0 = inline in the driver, for tests and debugging only)
worker_memory_mb: null  # local: MiB a worker may allocate (null = 3/4 of RAM / workers); past it its unit fails alone
strict: false         # exit non-zero if any episode is quarantined
retry_quarantined: false   # run units quarantined for bad input again, though their input is unchanged
ray:
  address: auto       # auto | HOST:PORT | local (start an embedded Ray)
  num_cpus_per_task: 1
  max_retries: 2

stages: [ingest, samples, pack]

ingest:
  image_batch_mb: 64  # images/clouds are appended to zarr in batches of at most this size

samples:
  kind: ft_pose       # dataset kind (contactkit.datasets.kinds)
  after: [ingest]
  split:
    by: episode_id    # group key hashed to a split (episode_id, or an episode.yaml key like tool)
    fractions: {train: 0.8, val: 0.1, test: 0.1}
    holdout: {}       # {split_name: [group, …]} sent to their own split
    seed: 0

pack:
  kind: ${samples.kind}
  after: samples
  split: ${samples.split}
  max_samples_per_shard: 1000
  max_shard_bytes: 268435456
