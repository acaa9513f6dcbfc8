# Quick profile: the whole pipeline in <= 15 min on 2 CPU cores (README main job).
name: quick
human_episodes: 150     # human-video corpus (paper: ~1M samples)
pretrain_steps: 500     # paper 250k iterations
adapt_episodes: 30      # paper ~400 robot episodes
adapt_steps: 150        # paper 80k
demos: 25               # paper 25 teleoperated demos
demo_noise: 0.25        # the expert's default teleoperation noise
bc_steps: 1000          # paper 30k; the policy update of each iteration uses the same number
iterations: 2           # paper 2
rollouts_per_iter: 20   # paper 20
finetune_steps: 100     # paper 8k
stage_eval_episodes: 10 # success of the intermediate iterations' policies (eval seeds)
eval_episodes: 50       # the BC stage and the final policy (the last iteration's), on the same eval seeds
repair_stride: 5        # DGAC on every 5th failed state (the deployment's replanning interval)
batch_size: 32
probe_states: 0         # the probe (~6.6 CPU-s per state) would break the 15-minute budget; dgacrl probe run=DIR
