# The paper's model sizes (Appendix "Network Architecture"): pi and f 16 layers / 12 heads / width 384,
# V 8 layers / 8 heads / width 384, H = 30, H' = 15. For GPUs; far too slow for the 2-core CPU machine.
# Values marked "not in paper" are our choices.
shapes:
  history: 15        # H'
  chunk: 30          # H
policy:
  layers: 16         # transformer decoder layers
  enc_layers: 4      # conditioning encoder (not in paper)
  heads: 12
  width: 384
  mlp_ratio: 4.0     # not in paper
  dropout: 0.1       # not in paper
  policy_history: 15 # human pretraining; robot policy training uses 1 (override policy.policy_history=1)
  flow_steps: 10     # not in paper
  relative_effector: true  # not in paper: hands relative to each object per visual token (docs/deviations.md)
dynamics:
  layers: 16
  heads: 12
  width: 384
  mlp_ratio: 4.0     # not in paper
  dropout: 0.1       # not in paper
  points_per_token: 1  # one token per point trajectory (not in paper)
  visual_weight: 100.0
  flow_steps: 10     # not in paper
  relative_actions: true  # not in paper: object-relative action features per future token (docs/deviations.md)
  tau_zero_prob: 0.5      # not in paper: half the samples at flow time 0, DGAC's one-step regime
value:
  layers: 8
  enc_layers: 2      # not in paper
  heads: 8
  width: 384
  mlp_ratio: 4.0     # not in paper
  dropout: 0.1       # not in paper
  points_per_token: 1
  gamma: 0.98        # not in paper; must equal the discount of value_target
  td_weight: 0.0     # 10 when deployed on robots
  relative_effector: true  # not in paper: hands relative to each object per state token (docs/deviations.md)
  point_frames: 1    # not in paper: V reads the points' current positions only (docs/deviations.md)
