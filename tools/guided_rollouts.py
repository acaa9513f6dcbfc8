"""Does value-guided chunk selection while acting turn failing layouts into successes? (``improve/guided.py``)

For iteration k of a finished ``dgacrl improve`` run, the policy that collected the iteration's rollouts,
with f and V as DGAC used them (``iterK/fv.pt``), acts on tuning seeds in each ``--modes`` entry:

- ``policy``: the plain policy (one sample per chunk decision);
- ``learned``: best of ``--candidates`` policy samples by V(f(o, a)) (what a real robot could do);
- ``simulator``: best by V of the state each candidate really reaches (simulation only: the ceiling of
  the selection with V as it is).

It prints each mode's success [95% Wilson interval], the paired counts against ``policy`` on the same seeds
(same noise stream per seed) and writes ``--json`` (with every seed's outcome, ``per_seed``). Usage::

    python tools/guided_rollouts.py RUN --iteration 1 --episodes 100 --first-seed 990100 \\
        --modes policy,learned,simulator --candidates 16
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path

import torch


def main(argv=None) -> int:
    from dgacrl.eval.probe import load_iteration
    from dgacrl.eval.rollout import run_episode
    from dgacrl.eval.stats import wilson_interval
    from dgacrl.improve.guided import GuidedActor, make_chunk_scorer
    from dgacrl.improve.run_setup import run_env, task_instruction
    from dgacrl.seeds import TUNE_SEED_BASE

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--iteration", type=int, default=1)
    ap.add_argument("--modes", default="policy,learned,simulator")
    ap.add_argument("--candidates", type=int, default=16)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--first-seed", type=int, default=TUNE_SEED_BASE)
    ap.add_argument("--guidance", type=float, default=None, help="CFG weight (default: the iteration's)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if not logging.getLogger().handlers:  # the package's progress lines ([improve] ...) on the console
        logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    if args.first_seed < TUNE_SEED_BASE or args.first_seed + args.episodes > TUNE_SEED_BASE + 10_000:
        raise SystemExit(f"--first-seed must keep the episodes in the tuning range {TUNE_SEED_BASE}..+10000.")
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    cfg, models, info, guidance, _, _ = load_iteration(Path(args.run), args.iteration)
    guidance = guidance if args.guidance is None else args.guidance
    for m in models.values():
        m.eval()
    env = run_env(cfg, info)
    instruction_id = info["vocab"].id(task_instruction(cfg))
    seeds = list(range(args.first_seed, args.first_seed + args.episodes))
    rows, outcome = {}, {}
    for mode in modes:
        n = 1 if mode == "policy" else args.candidates
        scorer = None if mode == "policy" else make_chunk_scorer(
            mode, models["value"], models["dynamics"], env, seed=cfg.seed, wrist_pose=cfg.dgac.wrist_pose)
        actor = GuidedActor(models["policy"], info["window"], instruction_id, scorer, n_candidates=n,
                            execute=cfg.execute, indicator=1, guidance=guidance)
        t0, succ, margins = time.perf_counter(), [], []
        for s in seeds:
            info_end = run_episode(env, actor.act, s, reset=lambda s=s: actor.reset(s))
            succ.append(bool(info_end["success"]) and not bool(info_end["invalid"]))
            margins.append(actor.stats.as_dict()["mean_margin"])
        k = sum(succ)
        lo, hi = wilson_interval(k, len(succ))
        outcome[mode] = succ
        rows[mode] = {"successes": k, "episodes": len(succ), "success_rate": k / len(succ), "ci95": [lo, hi],
                      "candidates": n, "seconds": time.perf_counter() - t0, "per_seed": succ,
                      "mean_margin": float(torch.tensor(margins).nanmean()) if n > 1 else None}
        print(f"{mode:10s} N={n:3d}: {k}/{len(succ)} = {k / len(succ):.0%} [{lo:.0%}, {hi:.0%}]  "
              f"({rows[mode]['seconds']:.0f} s)", flush=True)
    if "policy" in outcome:
        base = outcome["policy"]
        for mode in modes:
            if mode == "policy":
                continue
            won = sum(b and not a for a, b in zip(base, outcome[mode], strict=True))
            lost = sum(a and not b for a, b in zip(base, outcome[mode], strict=True))
            rows[mode]["paired_vs_policy"] = {"won": won, "lost": lost, "policy_failures": len(base) - sum(base)}
            print(f"{mode:10s} vs policy: +{won} seeds the policy fails, -{lost} it solves "
                  f"(of {len(base) - sum(base)} policy failures)", flush=True)
    env.close()
    out = {"run": str(args.run), "iteration": args.iteration, "first_seed": args.first_seed, "guidance": guidance,
           "execute": cfg.execute, "modes": rows}
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
