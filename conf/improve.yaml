# `dgacrl improve task=box robot=franka method=dgac seed=0 out=DIR`: the self-improvement pipeline.
# human videos -> pretrain -> robot adaptation -> BC on 25 demos -> 2 x (rollouts, fine-tune f/V,
# DGAC repair, advantage-conditioned update) -> evaluation. `-m method=bc,awr,recap,dgac seed=0,1,2`.
defaults:
  - improve_schema
  - profile: quick
  - model: cpu
  - _self_

task: box
robot: franka
method: dgac          # bc | bc_matched | filtered_bc | awr | recap | dgac | v1..v5 (improve/methods.py)
seed: 0
out: ${hydra:runtime.output_dir}
pretrained: null      # a models.pt to start from (skips recording + pretraining)
human_mixture: null   # human-video corpus "TASK[:W]" entries (record-human's mixture); [all] = every hand task.
                      # null: the Box family for task=box, [all] otherwise (one model serves both robots)
cache: outputs/cache  # pretraining/adaptation artifacts shared by runs with the same settings
eval_seed: 1000000    # first evaluation seed (all training/tuning seeds are below 1,000,000)
guidance: 1.5         # CFG weight when deploying advantage-conditioned policies (1 = conditional only)
policy_init: pretrained  # extraction starts from: pretrained (paper: same init every iteration) | previous
value_folds: 2        # cross-fitted V by episode (improve/crossfit.py); 1 = the paper's in-sample V
execute: null         # actions played per sampled chunk (null: H // 2)
threads: 1            # torch threads; >1 only on an otherwise idle machine (docs/platform.md: oversubscription)
workers: null         # rollout/eval worker processes, one torch thread each (null: the usable cores; dgacrl/cores.py)
dgac:
  n_candidates: 16    # paper N
  top_k: 8
  delta_v: 0.3
  delta_s: 0.3         # sim >= 0.3 <=> hand-relative scene distance <= 6 cm at sigma_s = 0.05
  similarity: relative # hand-relative object positions (layouts are randomized per episode); or geometric
  sigma_s: 0.05
  policy_steps: 5      # Euler steps inside DGAC (docs/dgac.md: 1 dynamics step ranks as well as 10)
  dynamics_steps: 1
  batch_size: 32
  bf16: false          # bfloat16 autocast (needs bf16 hardware): 3/1 steps + bf16 = 46 states/s on 2 threads
  reference_frame: failed # h~_t of the reference translated into the failed state's frame (hand 0 on hand 0),
                       # as the relative similarity matched it | absolute: as recorded (docs/dgac.md)
  scorer: learned      # learned = V(f(o,a)), the method | simulator | rollout: analysis tools of simulation
                       # (execute the candidates from the restored state; docs/improvement.md, "The loop's ceiling")
  rollout_states: null # scorer=rollout: score at most this many states per iteration (null: all)
cfgrl:
  percentile: 70.0    # paper: epsilon = 70th percentile of the advantages
  p_uncond: 0.1       # indicator dropout (trains the unconditional branch)
  label: paper        # which windows get I = 1: paper | per_step_cost | subgoal | time_to_go (docs/improvement.md)
  bin_steps: 10       # time-to-go bin width (label=time_to_go)
  bc_uncond: true     # BC also trains the null branch (dropout p_uncond): CFG's unconditional branch = BC
awr:
  beta: 0.5
  max_weight: 20.0
trainer:
  lr: 1.0e-4
  weight_decay: 1.0e-4
  grad_clip: 1.0
  log_every: 25
  checkpoint_every: 100
  val_every: 1000000
