# @package _global_
# Thesis ch. V data: a compliant sponge pushes or pivots a rigid block on a table (Drake FEM), one
# episode per unit (docs/deformable-rigid.md).
#   contactkit sim push --out RAW --episodes 600 --shape all --primitive all --seed 0
#   (= contactkit pipeline run fem_push_generate out=RAW generate_push.episodes=600)
# A killed run resumes; executor=ray scales out; a failed or toppled episode is quarantined in RAW/errors.jsonl.
defaults:
  - /executor: local   # executor=ray: configs/executor/ray.yaml
  - _self_

job: fem_push_generate
raw: null
out: ???              # the raw folder: <out>/<push_id>/ are the raw episodes

stages: [generate_push]

generate_push:
  episodes: 3
  seed: 0
  start: 0            # first episode index (extend a generation without redoing it)
  push:               # PushConfig fields (contactkit.sim.fem_push); others with +, e.g. +generate_push.push.cells=2
    shapes: [rectangle, triangle, pentagon]   # Table 5.1's blocks, drawn uniformly
    primitive: both   # push | pivot | both (even indices push, odd ones pivot)
  per_push: {}        # {index: {field: value}}: redo single episodes with other settings
  timeout_s: 900      # an episode running longer is quarantined (Drake hang)
