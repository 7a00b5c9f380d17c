# @package _global_
# Thesis ch. IV data: FEM presses of a sponge into terrain with Drake, one press per unit (docs/ndcf.md).
#   contactkit sim press --out RAW --episodes 200 --terrain all --seed 0
#   (= contactkit pipeline run fem_generate out=RAW generate.episodes=200)
# A killed run resumes; executor=ray scales out; a failed press is quarantined in RAW/errors.jsonl.
job: fem_generate
raw: null
out: ???              # the raw folder: <out>/<press_id>/ are the raw episodes
executor: local
workers: null
worker_memory_mb: null  # local: MiB each worker may allocate (null = 3/4 of RAM / workers)
strict: false
retry_quarantined: false   # run units quarantined for bad input again, though their input is unchanged
ray:
  address: auto
  num_cpus_per_task: 1
  max_retries: 2

stages: [generate]

generate:
  episodes: 3
  terrain: all        # box | curves | ridges | all (cycle)
  seed: 0
  start: 0            # first press index (extend a generation without redoing it)
  press: {}           # PressConfig fields (contactkit.sim.fem_press), e.g. {cells: 4}
  per_press: {}       # {index: {field: value}}: redo single presses with other settings
  timeout_s: 600      # a press running longer is quarantined (Drake hang)
