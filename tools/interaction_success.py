"""Scripted-expert success on the atomic interactions, per instruction parameter (95% Wilson CIs).

Each (task, parameter) cell runs ``--episodes`` seeded episodes (seeds 0, 1, ...) at noise ``--noise``.

    python tools/interaction_success.py [--embodiment hand] [--episodes 20] [--noise 0.0] [--tasks push lift]
"""

from __future__ import annotations

import argparse
import time


def cells(tasks: list[str]) -> list[tuple[str, dict]]:
    """(task, task_kwargs) for every instruction parameter value of each task."""
    from dgacrl.envs.tasks.interactions import PARAMETERS

    out = []
    for task in tasks:
        param = PARAMETERS[task]
        out += [(task, {param[0]: v}) for v in param[1]] if param else [(task, {})]
    return out


def main(argv: list[str] | None = None) -> list[dict]:
    from dgacrl.envs import make_env
    from dgacrl.envs.tasks.interactions import INTERACTIONS
    from dgacrl.eval.rollout import evaluate
    from dgacrl.experts import make_expert

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--embodiment", default="hand")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--noise", type=float, default=0.0)
    parser.add_argument("--tasks", nargs="+", default=list(INTERACTIONS))
    args = parser.parse_args(argv)
    rows = []
    print(f"{'task':<10}{'parameter':<18}{'success':>9}{'rate':>7}{'95% CI':>13}{'steps':>7}{'s':>6}")
    for task, kwargs in cells(args.tasks):
        env = make_env(task, args.embodiment, task_kwargs=kwargs)
        expert = make_expert(env, noise=args.noise, seed=0)
        t0 = time.perf_counter()
        stats = evaluate(env, expert.act, args.episodes, seed=0, reset=expert.reset)
        env.close()
        row = {"task": task, **kwargs, **stats.as_dict(), "seconds": time.perf_counter() - t0}
        rows.append(row)
        lo, hi = stats.ci95
        param = ",".join(f"{k}={v}" for k, v in kwargs.items()) or "-"
        print(f"{task:<10}{param:<18}{stats.successes:>5}/{stats.episodes:<3}{stats.success_rate:>7.0%}"
              f"{f'[{lo:.0%},{hi:.0%}]':>13}{row['mean_steps']:>7.0f}{row['seconds']:>6.1f}", flush=True)
    total = sum(r["successes"] for r in rows), sum(r["episodes"] for r in rows)
    print(f"all: {total[0]}/{total[1]} on {args.embodiment} at noise {args.noise}")
    return rows


if __name__ == "__main__":
    main()
