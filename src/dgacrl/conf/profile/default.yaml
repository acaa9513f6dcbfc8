# Default profile: the results of docs/results.md (2 CPU cores: ~1 h per run).
name: default
human_episodes: 400
pretrain_steps: 3000
adapt_episodes: 100
adapt_steps: 600
demos: 25
demo_noise: 0.25
bc_steps: 3000
iterations: 2
rollouts_per_iter: 20
finetune_steps: 400
stage_eval_episodes: 50
eval_episodes: 50
repair_stride: 5
batch_size: 32
probe_states: 100       # counterfactual probe after each iteration's DGAC (docs/dgac.md; ~6.6 CPU-s per state)
