# Model sizes for 2 CPU cores (the default). One joint training step (forward + backward of policy,
# dynamics and value) at batch 32 takes ~0.18 s on one core (budget 0.3 s): docs/models.md has the
# token counts and the measured times (tools/bench_models.py). Data sizes D, Lz, Lp default to the
# simulator's observation (DataShapes); set them from the data with ModelsConfig.with_shapes.
shapes:
  history: 15        # H' (paper 15)
  chunk: 10          # H (paper 30; 1 s at the sim's 10 Hz)
policy:
  layers: 4          # decoder layers (paper 16)
  enc_layers: 1      # conditioning-encoder layers (not given in the paper)
  heads: 4
  width: 128
  mlp_ratio: 4.0
  dropout: 0.0
  policy_history: 1  # frames of hist_* read by the policy (paper: 1 for robots, 15 for human pretraining)
  relative_effector: true  # hands relative to each object per visual token (docs/deviations.md; false: the paper's)
  flow_steps: 10
dynamics:
  layers: 4
  heads: 4
  width: 128
  mlp_ratio: 4.0
  dropout: 0.0
  points_per_token: 4  # 64 points -> 16 point tokens
  visual_weight: 1.0   # paper: 100 for DINO tokens; 1 for object tokens (docs/deviations.md)
  flow_steps: 10
  relative_actions: true  # object-relative action features per future token (docs/deviations.md; false: the paper's)
  tau_zero_prob: 0.5      # half the samples at flow time 0: DGAC's one-step prediction (docs/deviations.md)
value:
  layers: 2          # value-token decoder layers (paper 8)
  enc_layers: 2      # state-token encoder layers (not given in the paper)
  heads: 4
  width: 128
  mlp_ratio: 4.0
  dropout: 0.0
  points_per_token: 4
  gamma: 0.98        # must equal the discount of value_target (the window config)
  td_weight: 0.0     # 10 when deployed (paper "Training Details"), 0 during pretraining
  relative_effector: true  # hands relative to each object per state token (docs/deviations.md; false: the paper's)
  point_frames: 1    # V reads the points' current positions only (docs/deviations.md; null: all H', the paper's)
