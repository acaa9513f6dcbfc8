# `dgacrl` / `dgacrl demo`: the main job until the self-improvement loop lands (issue "self-improvement
# loop"): the scripted expert on Box for each embodiment, success rates with 95% intervals, one video each.
defaults:
  - demo_schema
  - _self_

task: box
embodiments: [franka, hand]
episodes: 20
noise: 0.0
seed: 1000
video: true
out: ${hydra:runtime.output_dir}
