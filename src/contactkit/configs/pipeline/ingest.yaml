# @package _global_
# The platform's first job: raw episodes → episode store → demo shards.
#   contactkit pipeline run ingest raw=DIR out=DIR [executor=ray ray.address=auto] [key=value …]
defaults:
  - /executor: local   # executor=ray: configs/executor/ray.yaml
  - _self_
  - /split@samples.split: by_episode

job: ingest
raw: ???              # folder of raw episode directories (docs/raw-format.md)
out: ???              # output root (docs/data-layout.md)

stages: [ingest, samples, pack]

ingest:
  image_batch_mb: 64  # MiB of images/clouds held at most: half buffered, half being appended to zarr

samples:
  kind: ft_pose       # dataset kind (contactkit.datasets.kinds)
  after: [ingest]
  # split: configs/split/by_episode.yaml (defaults list above)

pack:
  kind: ${samples.kind}
  after: samples
  split: ${samples.split}
  max_samples_per_shard: 1000
  max_shard_bytes: 268435456
