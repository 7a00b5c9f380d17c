# @package _global_
# Thesis ch. IV data: FEM presses of a sponge into terrain with Drake, one press per unit (docs/ndcf.md).
#   contactkit sim press --out RAW --episodes 200 --terrain all --seed 0
#   (= contactkit pipeline run fem_generate out=RAW generate.episodes=200)
# A killed run resumes; executor=ray scales out; a failed press is quarantined in RAW/errors.jsonl.
defaults:
  - /executor: local   # executor=ray: configs/executor/ray.yaml
  - _self_

job: fem_generate
raw: null
out: ???              # the raw folder: <out>/<press_id>/ are the raw episodes

stages: [generate]

generate:
  episodes: 3
  terrain: all        # box | curves | ridges | all (cycle)
  seed: 0
  start: 0            # first press index (extend a generation without redoing it)
  press: {}           # PressConfig fields (contactkit.sim.fem_press), e.g. {cells: 4}
  per_press: {}       # {index: {field: value}}: redo single presses with other settings
  timeout_s: 600      # a press running longer is quarantined (Drake hang)
