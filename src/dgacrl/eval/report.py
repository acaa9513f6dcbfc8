"""``report.md`` of an improve run: the success table and plots (success per stage; advantage
distributions of failed / repaired / successful states, as in the paper's appendix figure)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

SPLIT_NAMES = {0: "successful", 1: "failed", 2: "repaired"}


def verdict(results: dict) -> str:
    """One plain sentence on what the run's numbers can show: the change from the BC stage to the final policy
    with its 95% interval (``stats.difference_interval``), whether that excludes no change, and, for the quick
    profile, that its budgets are far below what the method needs (docs/results.md has the measured profiles)."""
    from dgacrl.eval.stats import difference_interval

    bc, final = results["stages"].get("bc"), results["final"]
    if bc is None:
        return ""
    n = results["eval_episodes"]
    d, lo, hi = difference_interval(bc["successes"], bc["episodes"], final["successes"], n)
    change = (f"BC {bc['successes']}/{bc['episodes']} -> final {final['successes']}/{n}: "
              f"{100 * d:+.0f} points [95% CI {100 * lo:+.0f}, {100 * hi:+.0f}]")
    if lo > 0:
        text = f"{change}; the final policy is better than its BC start"
    elif hi < 0:
        text = f"{change}; the final policy is worse than its BC start"
    else:
        text = f"{change}; this run shows no significant change"
    if results.get("profile") == "quick":
        text += (". The quick profile is too small to expect an improvement: its budgets are a small fraction of the "
                 "paper's, sized to run in minutes (src/dgacrl/conf/profile/quick.yaml), and even the larger profiles "
                 "measured in docs/results.md show no gain of DGAC over its BC start (Box / Franka, 3 seeds); "
                 "measure the method with profile=default over 3 seeds")
    return text + "."


def stage_rows(results: dict) -> list[tuple[str, dict]]:
    """``[(stage, result)]`` of every stage and the final evaluation, each with its 95% Wilson ``ci95``."""
    from dgacrl.eval.stats import wilson_interval

    rows = list(results["stages"].items())
    rows.append(("final", {**results["final"], "episodes": results["eval_episodes"]}))
    return [(n, r if "ci95" in r else {**r, "ci95": list(wilson_interval(r["successes"], r["episodes"]))})
            for n, r in rows]


def success_figure(results: dict):
    """Success per stage (BC, each iteration, final) as a curve with 95% Wilson intervals -> ``Figure``
    (object-oriented: no pyplot state, shown inline in a notebook, saved by ``plot_success``)."""
    from matplotlib.figure import Figure

    rows = stage_rows(results)
    x = np.arange(len(rows))
    rates = np.array([100 * r["success_rate"] for _, r in rows])
    lo = np.array([100 * r["ci95"][0] for _, r in rows])
    hi = np.array([100 * r["ci95"][1] for _, r in rows])
    fig = Figure(figsize=(4.5, 3))
    ax = fig.subplots()
    ax.errorbar(x, rates, yerr=[rates - lo, hi - rates], fmt="o-", color="#4C72B0", capsize=3)
    for i, r in enumerate(rates):
        ax.text(i + 0.08, r + 1, f"{r:.0f}", fontsize=8)
    ax.set_xticks(x, [n for n, _ in rows])
    ax.set_ylim(0, 105)
    ax.set_ylabel("success rate (%), 95% CI")
    ax.set_title(f"{results['task']}/{results['robot']} — {results['method']} (seed {results['seed']})", fontsize=9)
    fig.tight_layout()
    return fig


def plot_success(results: dict, path: Path) -> Path:
    success_figure(results).savefig(path, dpi=120)
    return path


def iteration_dirs(run: Path) -> list[Path]:
    """``run/iter1, iter2, ..., iter10`` in numeric order (a plain sort puts iter10 before iter2)."""
    its = [p for p in Path(run).glob("iter*") if p.is_dir() and p.name[4:].isdigit()]
    return sorted(its, key=lambda p: int(p.name[4:]))


def loss_figure(run: Path):
    """The policy's training loss of the BC stage and of each iteration's extraction (their CSV logs) ->
    ``Figure``, or None for a run without logs."""
    import csv

    from matplotlib.figure import Figure

    curves = []
    for name, d in [("bc", Path(run) / "bc")] + [(p.name, p / "policy") for p in iteration_dirs(run)]:
        files = sorted((d / "logs" / "csv").glob("version_*/metrics.csv"))
        if not files:
            continue
        with open(files[-1]) as f:
            rows = [r for r in csv.DictReader(f) if r.get("train/loss_policy")]
        if rows:
            curves.append((name, [int(r["step"]) for r in rows], [float(r["train/loss_policy"]) for r in rows]))
    if not curves:
        return None
    fig = Figure(figsize=(4.5, 3))
    ax = fig.subplots()
    for name, steps, loss in curves:
        ax.plot(steps, loss, label=name, lw=1)
    ax.set_yscale("log")
    ax.set_xlabel("step")
    ax.set_ylabel("policy flow loss")
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def advantage_table(run: Path, iteration: int) -> dict[str, np.ndarray] | None:
    """Advantages of the windows of an iteration, grouped as successful / failed / repaired."""
    path = Path(run) / f"iter{iteration}" / "labels.pt"
    if not path.is_file():
        return None
    labels = torch.load(path, weights_only=True)["labels"]
    if "advantage" not in labels:  # a method without advantages (success-filtered BC)
        return None
    adv, split = labels["advantage"].numpy(), labels["split"].numpy()
    return {name: adv[split == s] for s, name in SPLIT_NAMES.items()}


def advantage_figure(run: Path, iterations: int):
    """The advantage distributions of failed / repaired / successful windows per iteration (the paper's appendix
    figure) -> ``Figure``, or None for a run without iteration labels."""
    from matplotlib.figure import Figure

    tables = [(k, advantage_table(run, k)) for k in range(1, iterations + 1)]
    tables = [(k, t) for k, t in tables if t is not None]
    if not tables:
        return None
    fig = Figure(figsize=(4.5 * len(tables), 3))
    axes = fig.subplots(1, len(tables), squeeze=False)
    colors = {"successful": "#55A868", "failed": "#C44E52", "repaired": "#4C72B0"}
    for ax, (k, t) in zip(axes[0], tables):
        allv = np.concatenate([v for v in t.values() if len(v)])
        bins = np.linspace(allv.min(), allv.max() + 1e-6, 40)
        for name, v in t.items():
            if len(v):
                ax.hist(v, bins=bins, alpha=0.55, density=True, label=f"{name} ({len(v)})", color=colors[name])
        ax.set_title(f"advantage distribution, iteration {k}", fontsize=9)
        ax.set_xlabel("Â")
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def plot_advantages(run: Path, iterations: int, path: Path) -> Path | None:
    fig = advantage_figure(run, iterations)
    if fig is None:
        return None
    fig.savefig(path, dpi=120)
    return path


def video_lines(run: Path, videos: list[dict]) -> list[str]:
    """A table of the policy videos (``improve.loop.policy_videos``'s rows): one row per evaluation seed, one
    column per policy, each cell the GIF and the episode's outcome; only files that exist are linked."""
    videos = [v for v in videos if (run / v["path"]).is_file()]
    if not videos:
        return []
    policies = list(dict.fromkeys(v["policy"] for v in videos))
    cell = {(v["policy"], v["seed"]): v for v in videos}
    lines = ["", "Policies on the same evaluation seeds (each the episode of its evaluation on that seed):", "",
             "| seed | " + " | ".join(policies) + " |", "|---|" + "---|" * len(policies)]
    for seed in sorted({v["seed"] for v in videos}):
        row = []
        for p in policies:
            v = cell.get((p, seed))
            outcome = "success" if v and v["success"] else "failure"
            row.append(f"![{p}, seed {seed}: {outcome}]({v['path']})<br>{outcome}, {v['steps']} steps" if v else "")
        lines.append(f"| {seed} | " + " | ".join(row) + " |")
    return lines


def write_report(run: str | Path, results: dict, videos: list[dict] | None = None) -> Path:
    """``run/report.md`` (and its figures) from ``results``; ``videos``: the policy GIFs to show
    (``video_lines``)."""
    run = Path(run)
    lines = [f"# {results['task']} / {results['robot']} — method `{results['method']}`, seed {results['seed']}",
             "", f"Profile `{results['profile']}`; evaluation seeds from {results['final']['first_eval_seed']} "
             "(disjoint from every training seed).", "",
             "| stage | success [95% CI] | episodes | rollouts collected in the next stage |", "|---|---|---|---|"]
    for name, r in stage_rows(results):
        roll = r.get("rollouts")
        roll = f"{roll['successes']}/{roll['episodes']}" if roll else ""
        ci = f" [{100 * r['ci95'][0]:.0f}, {100 * r['ci95'][1]:.0f}]" if "ci95" in r else ""
        lines.append(f"| {name} | {100 * r['success_rate']:.0f}%{ci} | {r['episodes']} | {roll} |")
    if "dgac" in results:
        d = results["dgac"]
        lines += ["", f"DGAC: {d['failed_states']} failed states, {d['recoverable']} recoverable, "
                      f"{d['repaired']} repaired, {d['corrections_per_s']:.1f} states/s."]
        if d.get("scorer", "learned") != "learned":  # a simulation-only scorer (improve/sim_scorer.py)
            lines[-1] += (f" Scorer: {d['scorer']} (analysis of simulation, not the method), {d['scored_states']} "
                          f"states scored in {d['scorer_seconds']:.0f} s.")
    if verdict(results):
        lines += ["", f"Verdict: {verdict(results)}"]
    lines += ["", f"![success per stage]({plot_success(results, run / 'success.png').name})"]
    adv = plot_advantages(run, len(results["stages"]) - 1, run / "advantages.png")
    if adv is not None:
        lines += ["", f"![advantage distributions]({adv.name})"]
    loss = loss_figure(run)
    if loss is not None:
        loss.savefig(run / "policy_loss.png", dpi=120)
        lines += ["", "![policy training loss of BC and each extraction](policy_loss.png)"]
    lines += video_lines(run, videos or [])
    if "seconds" in results:
        lines += ["", "Seconds per stage: " + ", ".join(f"{k} {v:.0f}" for k, v in results["seconds"].items())]
    hydra = [f"`{p.relative_to(run)}`" for p in (run / ".hydra" / "config.yaml", run / ".hydra" / "overrides.yaml")
             if p.is_file()]
    lines += ["", "Settings: `stages.json` → `config`" + (f"; the command's config and overrides: {', '.join(hydra)}"
                                                           if hydra else "") + ".",
              "The whole run on one global step (every training's losses end to end, each stage's success with its "
              f"interval, rollouts, DGAC's counts): `tensorboard --logdir {run / 'logs' / 'run'}` (CSV: "
              "`logs/run/csv/metrics.csv`); each training's own logs under its `logs/`."]
    path = run / "report.md"
    path.write_text("\n".join(lines) + "\n")
    return path
