# `dgacrl expert-success`: expert success over seeded episodes per embodiment and noise level.
defaults:
  - expert_success_schema
  - _self_

task: box
embodiments: [franka, hand]
noise_levels: [0.0, 0.25, 0.5, 1.0]
episodes: 50
seed: 0
out: ${hydra:runtime.output_dir}
