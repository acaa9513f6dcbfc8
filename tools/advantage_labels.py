"""What each advantage label (``cfgrl.label``) makes of a finished run's extraction set (issue 11, items 3-4).

    python tools/advantage_labels.py RUN --iteration K [--labels paper,per_step_cost,...] [--json OUT]

Rebuilds iteration K's extraction set (D_succ ∪ D_fail of the demos and the rollouts of iterations 1..K, the
repairs of ``iterK/labels.pt``), scores it with the value model DGAC used (``iterK/fv.pt``) under every label
and prints, per label: eps, where the I = 1 set comes from (successful / failed / repaired windows), the share
of demo windows with I = 1, the I = 1 rate of successful windows early (first quarter of the episode) and late
(last quarter), corr(I, T - t) over successful windows (negative: I follows time-to-go, the failure mode of the
Eq. with a discounted sparse value), and the mean Â of successful / failed windows against the mean predicted
gain of the repaired ones. ``paper@H`` is the Eq. at the chunk's horizon H (the labels before item 4; every
other row scores real and repaired windows at H - 1). ``subgoal`` replays the episodes in the simulator (the
episode format stores no per-frame subgoal). The run must not be running (its store is locked): copy it first.
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace
from pathlib import Path

import torch

from dgacrl.data.windows import EpisodeWindows
from dgacrl.improve import advantage as A
from dgacrl.improve.loop import open_store, read_run
from dgacrl.improve.run_setup import run_env
from dgacrl.train.bundle import load_bundle


def extraction_set(store, window, vocab, k: int) -> EpisodeWindows:
    """Iteration k's ``all_set``: D_succ then D_fail of the demos and rollouts 1..k, in store order."""
    sources = ("demo",) + tuple(f"rollout_iter{j}" for j in range(1, k + 1))
    eps = store.episodes("success", sources=sources, require=True) + store.episodes("fail", sources=sources)
    return EpisodeWindows(eps, replace(window, indicator=1), vocab)


def label_rows(run: Path, k: int, labels: list[str], percentile: float = A.DEFAULT_PERCENTILE,
               bin_steps: int = 10) -> list[dict]:
    cfg, _ = read_run(run)
    models, info = load_bundle(run / f"iter{k}" / "fv.pt")
    saved = torch.load(run / f"iter{k}" / "labels.pt", weights_only=True)
    relabels = saved["relabels"]
    if "value_gain" not in relabels:  # a method without repairs
        relabels = {**relabels, "value_gain": torch.zeros(len(relabels["index"]))}
    with open_store(cfg, info) as store:
        ds = extraction_set(store, info["window"], info["vocab"], k)
    if len(ds) != len(saved["labels"]["advantage"]):
        raise RuntimeError(f"rebuilt {len(ds)} windows for iteration {k}, its labels.pt has "
                           f"{len(saved['labels']['advantage'])}: the store does not match the run.")
    subgoal = None
    if "subgoal" in labels:
        env = run_env(cfg, info)
        try:
            subgoal = A.replay_subgoals(env, ds)
        finally:
            env.close()
    rows = []
    for name in labels:
        label, horizon = ("paper", ds.cfg.chunk) if name == "paper@H" else (name, None)
        out = A.extraction_set_labels(models["value"], ds, relabels, label, percentile, bin_steps,
                                      subgoal=subgoal, horizon=horizon)
        rows.append({**out.stats.as_dict(), "label": name, "epsilon": out.epsilon})
    return rows


def _f(x, pct=False) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "—"
    return f"{100 * x:.0f}%" if pct else f"{x:+.3f}"


def table(rows: list[dict]) -> str:
    head = ("| label | ε | I = 1 windows | from succ · fail · repaired | demo windows I = 1 "
            "| succ I = 1 early · late | corr(I, T − t) | mean Â succ · fail · repaired gain |")
    lines = [head, "|" + "---|" * 8]
    for r in rows:
        lines.append(
            f"| {r['label']} | {_f(r['epsilon'])} | {r['positive']} of {r['windows']} | "
            f"{_f(r['positive_from_success'], 1)} · {_f(r['positive_from_fail'], 1)} · "
            f"{_f(r['positive_from_repair'], 1)} | {_f(r['demo_positive'], 1)} | "
            f"{_f(r['success_positive_early'], 1)} · {_f(r['success_positive_late'], 1)} | "
            f"{_f(r['corr_indicator_time_to_go'])} | {_f(r['mean_adv_success'])} · {_f(r['mean_adv_fail'])} · "
            f"{_f(r['mean_gain_repair'])} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run", type=Path)
    ap.add_argument("--iteration", type=int, default=1)
    ap.add_argument("--labels", default="paper@H," + ",".join(A.LABELS))
    ap.add_argument("--percentile", type=float, default=A.DEFAULT_PERCENTILE)
    ap.add_argument("--bin-steps", type=int, default=10)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    labels = [x.strip() for x in args.labels.split(",") if x.strip()]
    for name in labels:
        if name != "paper@H":
            A.check_label(name)
    rows = label_rows(args.run, args.iteration, labels, args.percentile, args.bin_steps)
    print(f"{args.run}, iteration {args.iteration}:")
    print(table(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    main()
