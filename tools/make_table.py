"""Success table of finished ``dgacrl improve`` runs, like the paper's Tables 1–2.

    python tools/make_table.py RUN_DIR [RUN_DIR ...] [--eval-seed S] [--out table.md] [--figure curves.png]
        [--bc-stage]

Runs are grouped by (method, task/robot); each cell pools the final evaluations of its seeds
(successes / episodes, with a 95% Wilson interval) and lists the per-seed rates. With ``--eval-seed``
the ``eval_S.json`` of each run (``dgacrl eval``) is used instead of results.json's final block. Also
accepts Hydra multirun directories (every sub-directory with a results.json). ``--figure`` plots each method's
success over the stages (BC, iterations, final), pooled over its seeds, with 95% Wilson intervals: the curve of
every run's report.md, aggregated. ``--bc-stage`` adds the row ``bc (BC stage)``: each loop run's BC stage
where it was evaluated on as many episodes as the final policy (``profile.stage_eval_episodes`` =
``profile.eval_episodes``; the same evaluation seeds) — what ``method=bc`` with that seed gives, without running it;
runs of one seed share their BC stage, which is counted once.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import defaultdict
from pathlib import Path

from dgacrl.eval.stats import wilson_interval
from dgacrl.improve.methods import METHODS


def find_runs(paths: list[str]) -> list[Path]:
    runs = []
    for p in map(Path, paths):
        if (p / "results.json").is_file():
            runs.append(p)
        else:
            runs += sorted(r.parent for r in p.rglob("results.json"))
    if not runs:
        raise SystemExit(f"make_table: no results.json under {paths}.")
    return runs


def read_results(run: Path) -> dict:
    """``run/results.json``, with ``policy_init`` and ``human_mixture`` from ``stages.json`` for runs from before
    results had them."""
    res = json.loads((run / "results.json").read_text())
    missing = [k for k in ("policy_init", "human_mixture") if k not in res]
    if missing and (run / "stages.json").is_file():
        config = json.loads((run / "stages.json").read_text())["config"]
        res.update({k: config.get(k) for k in missing})
    res["policy_init"] = res.get("policy_init") or "pretrained"
    return res


#: the row of the loop runs' BC stages (``--bc-stage``)
BC_STAGE_ROW = "bc (BC stage)"


def add_bc_stage(cells: dict, res: dict, run: Path) -> None:
    """Count ``res``'s BC stage in the ``BC_STAGE_ROW`` cell of its task when it was evaluated like the final policy;
    a seed already counted must agree (runs of one seed and settings share their BC stage)."""
    bc = res["stages"].get("bc", {})
    if res["method"] == "bc" or bc.get("episodes") != res["eval_episodes"]:
        return
    cell = cells[(BC_STAGE_ROW, f"{res['task']}/{res['robot']}")]
    rate = bc["successes"] / bc["episodes"]
    if res["seed"] in cell["per_seed"]:
        if cell["per_seed"][res["seed"]] != rate:
            raise SystemExit(f"make_table: the BC stages of seed {res['seed']} differ ({run} has {rate:.2f}): pass "
                             "runs of one setting, or leave out --bc-stage.")
        return
    cell["successes"] += bc["successes"]
    cell["episodes"] += bc["episodes"]
    cell["per_seed"][res["seed"]] = rate


def collect(runs: list[Path], eval_seed: int | None = None, bc_stage: bool = False) -> dict:
    cells: dict = defaultdict(lambda: {"successes": 0, "episodes": 0, "per_seed": {}, "bc": []})
    for run in runs:
        res = read_results(run)
        if bc_stage and eval_seed is None:
            add_bc_stage(cells, res, run)
        if eval_seed is not None:
            ev = json.loads((run / f"eval_{eval_seed}.json").read_text())
            succ, n = int(round(ev["success_rate"] * ev["episodes"])), ev["episodes"]
        else:
            succ, n = res["final"]["successes"], res["eval_episodes"]
        cell = cells[(row_label(res), f"{res['task']}/{res['robot']}")]
        if res["seed"] in cell["per_seed"]:
            raise SystemExit(f"make_table: two runs of {row_label(res)} on {res['task']}/{res['robot']} with seed "
                             f"{res['seed']} (the second is {run}); pass each (method, seed) once.")
        cell["successes"] += succ
        cell["episodes"] += n
        cell["per_seed"][res["seed"]] = succ / n
        cell["bc"].append(res["stages"]["bc"]["success_rate"])
    return cells


def row_label(res: dict) -> str:
    """The table row of a run: its method, plus any non-default variant (e.g. ``policy_init=previous``, a
    simulation-only DGAC scorer ``scorer=simulator``, a human corpus set by ``human_mixture=[...]``)."""
    variants = []
    init = res.get("policy_init", "pretrained")
    if init != "pretrained":
        variants.append(f"policy_init={init}")
    if res.get("human_mixture"):
        variants.append(f"human_mixture=[{','.join(res['human_mixture'])}]")
    scorer = (res.get("dgac") or {}).get("scorer", "learned")
    if scorer != "learned":
        variants.append(f"scorer={scorer}")
    return res["method"] + (f" ({', '.join(variants)})" if variants else "")


def stage_curves(runs: list[Path]) -> dict:
    """``{(row label, task/robot): {stage: [successes, episodes]}}`` pooled over seeds; stages in run order, the
    final evaluation last (``final``)."""
    curves: dict = defaultdict(dict)
    for run in runs:
        res = read_results(run)
        curve = curves[(row_label(res), f"{res['task']}/{res['robot']}")]
        stages = [(s, v) for s, v in res["stages"].items() if "episodes" in v and "successes" in v]
        stages.append(("final", {"successes": res["final"]["successes"], "episodes": res["eval_episodes"]}))
        for stage, v in stages:
            pooled = curve.setdefault(stage, [0, 0])
            pooled[0] += int(v["successes"])
            pooled[1] += int(v["episodes"])
    return curves


def plot_curves(curves: dict, path: str) -> str:
    """One panel per task/robot, one line per method: pooled success per stage with its 95% Wilson interval."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({t for _, t in curves})
    fig, axes = plt.subplots(1, len(tasks), figsize=(5 * len(tasks), 3.6), squeeze=False)
    for ax, task in zip(axes[0], tasks, strict=True):
        for (label, t), curve in sorted(curves.items()):
            if t != task:
                continue
            names = list(curve)
            rate = [100 * s / n for s, n in curve.values()]
            ci = [wilson_interval(s, n) for s, n in curve.values()]
            err = [[r - 100 * lo for r, (lo, _) in zip(rate, ci)], [100 * hi - r for r, (_, hi) in zip(rate, ci)]]
            ax.errorbar(range(len(names)), rate, yerr=err, marker="o", capsize=3, label=label)
            ax.set_xticks(range(len(names)), names)
        ax.set_title(task)
        ax.set_ylabel("success (%)")
        ax.set_ylim(0, 100)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _row_order(labels: set[str]) -> list[str]:
    """BC stage first, then the methods in ``METHODS`` order, then their variants, each group sorted."""
    def key(label: str):
        base = label.split(" (")[0]
        return (label != BC_STAGE_ROW, list(METHODS).index(base) if base in METHODS else len(METHODS), label)
    return sorted(labels, key=key)


def render(cells: dict) -> str:
    """The markdown table: one row per method (variant), one column per task/robot, and with several tasks an
    ``average`` column (the mean of the per-task rates, like the paper's Table 1; ``—`` with the count of
    tasks where a row misses some, rather than an average over fewer)."""
    tasks = sorted({t for _, t in cells})
    average = len(tasks) > 1
    head = "| method | " + " | ".join(tasks) + (" | average |" if average else " |")
    lines = [head, "|" + "---|" * (len(tasks) + 1 + average)]
    for m in _row_order({m for m, _ in cells}):
        row, rates = [f"{m}"], []
        for t in tasks:
            c = cells.get((m, t))
            if c is None:
                row.append("—")
                continue
            lo, hi = wilson_interval(c["successes"], c["episodes"])
            seeds = ", ".join(f"{100 * v:.0f}" for _, v in sorted(c["per_seed"].items()))
            rates.append(c["successes"] / c["episodes"])
            row.append(f"{100 * rates[-1]:.1f} [{100 * lo:.0f}, {100 * hi:.0f}] "
                       f"({c['successes']}/{c['episodes']}; seeds: {seeds})")
        if average:
            row.append(f"{100 * sum(rates) / len(rates):.1f}" if len(rates) == len(tasks)
                       else f"— ({len(rates)} of {len(tasks)} tasks)")
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def main(argv=None) -> str:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--eval-seed", type=int, default=None)
    ap.add_argument("--out", default=None)
    ap.add_argument("--figure", default=None, help="also write the success-over-stages curves here (PNG)")
    ap.add_argument("--bc-stage", action="store_true",
                    help="add the loop runs' BC stages as a 'bc' row (where evaluated like the final policy)")
    args = ap.parse_args(argv)
    if args.bc_stage and args.eval_seed is not None:
        raise SystemExit("make_table: --bc-stage reads the runs' own BC-stage evaluations; it cannot be combined "
                         "with --eval-seed.")
    runs = find_runs(args.runs)
    table = render(collect(runs, args.eval_seed, args.bc_stage))
    print(table)
    if args.out:
        Path(args.out).write_text(table + "\n")
    if args.figure:
        print(f"curves: {plot_curves(stage_curves(runs), args.figure)}")
    return table


if __name__ == "__main__":
    sys.exit(main() and 0)
