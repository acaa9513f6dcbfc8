# `dgacrl improve task=box robot=franka method=dgac seed=0 out=DIR`: the self-improvement pipeline.
# human videos -> pretrain -> robot adaptation -> BC on 25 demos -> 2 x (rollouts, fine-tune f/V,
# DGAC repair, advantage-conditioned update) -> evaluation. `-m method=bc,awr,recap,dgac seed=0,1,2`.
defaults:
  - improve_schema
  - profile: quick
  - model: cpu
  - _self_

task: box
robot: auto           # the task's robot: franka for box / sweep, stretch for the other suite tasks (docs/tasks.md)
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
# dgac.*, cfgrl.*, awr.*: every setting and its default is defined once, in src/dgacrl/config.py (DGACSchema,
# CFGRLSchema, AWRSchema, with what each means); override on the command line, e.g. dgac.delta_s=0.2
# cfgrl.label=per_step_cost (docs/dgac.md, docs/improvement.md). Below: only what differs from the schemas.
trainer:               # TrainerSchema; max_steps and batch_size are set per stage by the profile
  checkpoint_every: 100
  val_every: 1000000
