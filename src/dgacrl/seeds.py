"""Every env-reset seed range of dgacrl, defined once.

Training and tuning use seeds below ``EVAL_SEED_BASE``; a run of ``dgacrl improve`` with ``seed`` s draws its
demos, rollouts and adaptation scenes from ``s * SEED_STRIDE + offset`` (all below the base for s < 9);
tuning (choosing a design or a threshold, ``tools/extraction_study.py``) uses ``TUNE_SEED_BASE``.. (below the base,
above every run's training seeds for s < 9); evaluation starts at the base, held-out probe states at 5,000,000.
"""

#: seeds of env resets: everything used to train or tune stays below this; evaluation starts at it
EVAL_SEED_BASE = 1_000_000
#: seed offsets of the training-time env resets of one run (all < EVAL_SEED_BASE for seed < 9)
DEMO_SEEDS, ROLLOUT_SEEDS, ADAPT_SEEDS = 0, 20_000, 60_000
SEED_STRIDE = 100_000
#: env resets for tuning: disjoint from the evaluation seeds and from the training seeds of runs with seed < 9
TUNE_SEED_BASE = 990_000
