# `dgacrl probe run=DIR [iteration=K states=M candidates=K seed=S out=FILE]` (or `bundle=FILE data=DIR`):
# the counterfactual probe of DGAC's selection (docs/dgac.md). Typed and validated by config.ProbeConfig.
run: null          # a `dgacrl improve` run directory
iteration: null    # its iteration k (iterK/fv.pt); null: the last one
bundle: null       # or a pretrained models.pt ...
data: null         # ... with its human corpus (D_succ); the scripted human plays the states
task: box          # bundle mode: the hand task (one without an instruction parameter)
states: 100        # held-out states probed
candidates: 8      # chunks per state: executed, perturbed, DGAC's composed (half, where a reference exists)
dgac_candidates: null  # DGAC's composed ones among them (null: half; candidates-1: DGAC's own choice, all but the executed)
per_episode: 5     # states drawn per rollout
seed: 5000000      # first rollout seed (>= 1,000,000; disjoint from training, eval and the 3M/4M ground truth)
out: null          # default: RUN/probe.json, or probe.json next to the bundle
threads: 1         # torch threads per process
workers: 2         # processes the episodes are split over (fork; one core each)
dump: null         # also write the per-state records with V's inputs (FILE.pt; tools/value_ranking.py)
reference_frame: null  # DGAC's reference frame, failed | absolute (docs/dgac.md); null: the run's dgac setting
