# `dgacrl pretrain data=DIR out=DIR`: joint human-video pretraining of π, f, V (paper, Training Details).
# Model sizes come from src/dgacrl/conf/model/<preset>.yaml (cpu by default; `model=paper` for GPUs).
defaults:
  - pretrain_schema
  - model: cpu
  - _self_

data: ???
out: ???
seed: 0
val_fraction: 0.1
indicator: 2       # I of every sample; 2 = null (human videos carry no improvement label)
# H', H and gamma come from the model preset (model.shapes.history, model.shapes.chunk, model.value.gamma)
trainer:
  max_steps: 1500
  batch_size: 32   # paper 20 per GPU x 4
  lr: 1.0e-4       # AdamW (paper)
  weight_decay: 1.0e-4
  grad_clip: 1.0
  val_every: 500
  checkpoint_every: 250
  log_every: 25
  threads: 1
metrics:
  dynamics_windows: 512
  policy_episodes: 50
  policy_task: box
  policy_embodiment: hand
  first_eval_seed: 100000
  per_object_baseline_steps: 3000  # the per-object MLP baseline of f's figures (0: off); eval/dynamics_baselines.py
