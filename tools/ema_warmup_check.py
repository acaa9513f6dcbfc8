"""Does the weight average lag a short BC stage? BC from a human-pretrained bundle on a finished run's demos, with
or without the EMA of the weights (and its warm-up), evaluated on tuning seeds (docs/results.md, "Weight averaging
with a warm-up").

    python tools/ema_warmup_check.py RUN --pretrained PRETRAINED/models.pt --ema-decay 0.999|null
        [--no-warmup] [--seed 0] [--steps 1000] [--episodes 300] [--first-seed 990100] [--json OUT]
        [--policy-set relative_effector=true] [--demos N]

``RUN``: a ``dgacrl improve`` run directory (its store holds the demos: its BC stage must have begun);
``PRETRAINED``: the bundle its BC stage started from (the run's pretraining cache entry). ``--policy-set``:
``PolicyConfig`` switches that add zero-initialized parameters to the pretrained policy (e.g. the hands relative
to each object, ``relative_effector``), trained in the BC stage. ``--demos N``: BC on the run's first N demos
only (how BC scales with the demo budget).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

import torch
import yaml


def main(argv=None) -> int:
    from dgacrl.config import parse_assignments
    from dgacrl.data.windows import EpisodeWindows
    from dgacrl.improve.loop import open_store, read_run
    from dgacrl.improve.policy_update import train_policy
    from dgacrl.improve.rollouts import make_policy, record
    from dgacrl.improve.run_setup import rollout_env, task_instruction
    from dgacrl.seeds import TUNE_SEED_BASE
    from dgacrl.train.bundle import load_bundle

    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("run")
    ap.add_argument("--pretrained", required=True)
    ap.add_argument("--ema-decay", default="0.999", help="a decay in (0, 1), or null for the last iterate")
    ap.add_argument("--no-warmup", action="store_true", help="a plain decay (trainer.ema_warmup=false)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=300)
    ap.add_argument("--first-seed", type=int, default=TUNE_SEED_BASE + 100)
    ap.add_argument("--json", default=None)
    ap.add_argument("--policy-set", action="append", default=[], help="PolicyConfig key=value added before BC")
    ap.add_argument("--demos", type=int, default=None, help="BC on the first N of the run's demos (default: all)")
    args = ap.parse_args(argv)
    if args.first_seed < TUNE_SEED_BASE or args.first_seed + args.episodes > TUNE_SEED_BASE + 10_000:
        raise SystemExit(f"--first-seed must keep the episodes in the tuning range {TUNE_SEED_BASE}..+10000.")
    torch.set_num_threads(1)
    run = Path(args.run)
    cfg = read_run(run)[0]  # the run's profile as it recorded it
    cfg = replace(cfg, policy_init="previous", seed=args.seed,
                  trainer=replace(cfg.trainer, ema_decay=yaml.safe_load(args.ema_decay), ema_warmup=not args.no_warmup))
    cfg.validate()
    overrides = parse_assignments(args.policy_set)
    info = load_bundle(args.pretrained)[1]
    store = open_store(cfg, info)
    try:
        demos = store.episodes("success", sources=("demo",), require=True)
    finally:
        store.close()
    if args.demos is not None:
        if not 1 <= args.demos <= len(demos):
            raise SystemExit(f"--demos must be in 1..{len(demos)} (the run's demos), got {args.demos}.")
        demos = demos[: args.demos]
    windows = EpisodeWindows(demos, replace(info["window"], indicator=1), info["vocab"])
    with tempfile.TemporaryDirectory() as tmp:
        policy = train_policy(cfg, Path(args.pretrained), windows, Path(tmp), "bc", args.steps, overrides)
    deployed = make_policy(policy, info, task_instruction(cfg), guidance=1.0, execute=cfg.execute)
    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    _, st = record(rollout_env(cfg, info), deployed, seeds, "tune", desc="eval", workers=1, frames=False)
    res = {"run": str(run), "ema_decay": cfg.trainer.ema_decay, "ema_warmup": cfg.trainer.ema_warmup,
           "seed": args.seed, "steps": args.steps, "policy_overrides": overrides, "demos": len(demos), "first_seed": args.first_seed,
           "successes": st.successes, "episodes": st.episodes, "ci95": list(st.ci95)}
    print(json.dumps(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
