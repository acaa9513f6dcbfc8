# `dgacrl expert-success`: expert success over seeded episodes per task, embodiment and noise level.
# tasks=[suite] runs the paper's whole task suite; embodiments=null runs every embodiment of each task.
defaults:
  - expert_success_schema
  - _self_

tasks: [box]
embodiments: null
noise_levels: [0.0, 0.25, 0.5, 1.0]
episodes: 50
seed: 0
out: ${hydra:runtime.output_dir}
