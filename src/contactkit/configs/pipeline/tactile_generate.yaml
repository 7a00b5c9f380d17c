# @package _global_
# Thesis ch. VI data: the simulated GelSight grasp-and-poke lab, one episode per unit (docs/tactile.md).
#   contactkit sim tactile --out RAW --episodes 300 --task all --objects all --seed 0
#   (= contactkit pipeline run tactile_generate out=RAW generate_tactile.episodes=300)
# A killed run resumes; executor=ray scales out; a failed episode is quarantined in RAW/errors.jsonl.
defaults:
  - /executor: local   # executor=ray: configs/executor/ray.yaml
  - _self_

job: tactile_generate
raw: null
out: ???              # the raw folder: <out>/<tac_id>/ are the raw episodes

stages: [generate_tactile]

generate_tactile:
  episodes: 3
  seed: 0
  start: 0            # first episode index (extend a generation without redoing it)
  tactile:            # TactileConfig fields (contactkit.sim.tactile); others with +, e.g. +generate_tactile.tactile.grasps=2
    task: all         # depth | displace | poke | all (episode i: depth, displace, poke by i mod 3)
    objects: all      # train | test | all (Table 6.1: cylinder, rectangle, quarter_cylinder | slanted_rectangle, wrench, screwdriver), or a quoted comma list of names: 'cylinder,wrench'
    image_size: [320, 240]   # tactile frames (W, H); the CPU preset renders 160x120
  per_tactile: {}     # {index: {field: value}}: redo single episodes with other settings
  timeout_s: 600
