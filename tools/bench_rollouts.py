"""Evaluation wall time: TorchRL collectors on W workers vs. the sequential step loop, measured in one run.

Both play a bundle's policy (``make_policy_module`` / its step-by-step twin ``PolicyActor``) on the same
evaluation seeds; the episode of a seed is the same on both paths (noise from the episode's seed), so the
tool also checks that successes and lengths agree seed by seed. Goal: ratio >= 1.7 on 2 cores. The same seeds
in W independent forked copies of the loop give the machine's own ceiling (``machine_ratio``), and in W
forked copies of TorchRL's in-process ``env.rollout`` with the module (``independent_torchrl_ratio``) the
collectors' path without its workers' machinery. The seeds run in ``--rounds`` consecutive parts, the paths in
turn (forward, then backward, ...), so a load that comes and goes on a shared machine weighs on all alike.

    python tools/bench_rollouts.py BUNDLE [--task box --robot franka --episodes 50 --workers 2 --rounds 1] [--profile 6]

``BUNDLE``: a ``models.pt`` of ``dgacrl improve`` (e.g. ``RUN/final_policy.pt``) or ``dgacrl pretrain``.
"""

from __future__ import annotations

import argparse
import json
import os
import time


def sequential(env, actor, seeds: list[int]) -> list[tuple[bool, int]]:
    """The loop the collectors replaced: one gymnasium episode after another in this process."""
    from dgacrl import keys
    from dgacrl.eval.rollout import run_episode

    out = []
    for s in seeds:
        info = run_episode(env, actor.act, s, reset=lambda s=s: actor.reset(s))
        out.append((bool(info[keys.SUCCESS]), int(info["steps"])))
    return out


def independent(play, seeds: list[int], processes: int) -> list[tuple[bool, int]]:
    """``play(seeds) -> [(success, steps)]`` in ``processes`` forked processes, each on ``seeds[w::W]``, sharing
    nothing (no collector, no IPC but the results): with the sequential loop, the machine's own ceiling for W
    workers; with TorchRL's in-process ``env.rollout``, the same without the collector's machinery."""
    import multiprocessing as mp

    ctx = mp.get_context("fork")
    queue = ctx.Queue()

    def work(w):
        queue.put((w, play(seeds[w::processes])))

    procs = [ctx.Process(target=work, args=(w,)) for w in range(processes)]
    for p in procs:
        p.start()
    parts = dict(queue.get() for _ in procs)
    for p in procs:
        p.join()
    out = [None] * len(seeds)
    for w, part in parts.items():
        out[w::processes] = part
    return out


def _cpu(a, b) -> float:
    """CPU seconds (user + system) of this process and its finished children between ``os.times()`` a and b."""
    return (b.user - a.user) + (b.system - a.system) + (b.children_user - a.children_user) + \
        (b.children_system - a.children_system)


def call_profile(play, seeds: list[int]) -> dict:
    """``play(seeds)`` under ``cProfile`` in this process: its Python function calls, their time, the time spent in
    the functions of TorchRL and TensorDict themselves (``tottime``, their own code only) and in ``torch.nn`` linear
    layers (the policy's work, the same on both paths) -> a dict of seconds and counts."""
    import cProfile
    import pstats

    prof = cProfile.Profile()
    prof.enable()
    steps = sum(n for _, n in play(seeds))
    prof.disable()
    stats = pstats.Stats(prof).stats  # (file, line, name) -> (primitive calls, calls, tottime, cumtime, callers)
    own = sum(v[2] for (f, _, _), v in stats.items() if "/torchrl/" in f or "/tensordict/" in f)
    linear = sum(v[2] for (_, _, name), v in stats.items() if name == "<built-in method torch._C._nn.linear>")
    calls = sum(v[1] for v in stats.values())
    return {"steps": steps, "calls": calls, "calls_per_step": round(calls / max(steps, 1)),
            "profiled_s": round(sum(v[2] for v in stats.values()), 2), "torchrl_tensordict_s": round(own, 2),
            "linear_s": round(linear, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("bundle")
    ap.add_argument("--task", default="box")
    ap.add_argument("--robot", default="franka")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=1_000_000)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--guidance", type=float, default=None, help="CFG weight (default: the bundle's, else 1)")
    ap.add_argument("--profile", type=int, default=0,
                    help="also profile this many episodes of the loop and of TorchRL's env.rollout in this process "
                         "(call_profile: Python calls per step, time in TorchRL/TensorDict's own code)")
    args = ap.parse_args()
    if args.episodes < 1 or args.workers < 1 or args.rounds < 1 or args.profile < 0:
        ap.error("--episodes, --workers and --rounds must be >= 1 and --profile >= 0")

    import torch

    from dgacrl.eval.collect import RolloutEnv, collect_episodes
    from dgacrl.eval.policy_actor import PolicyActor
    from dgacrl.eval.policy_module import make_policy_module
    from dgacrl.train.bundle import load_bundle

    torch.set_num_threads(1)
    models, info = load_bundle(args.bundle)
    guidance = args.guidance if args.guidance is not None else float(info["extra"].get("guidance", 1.0))
    env = RolloutEnv(args.task, args.robot, {"history": info["window"].history,
                                             "n_points": info["config"].shapes.n_points})
    gym_env = env.gym()
    iid = info["vocab"].id(gym_env.unwrapped.instruction)
    seeds = list(range(args.seed, args.seed + args.episodes))

    actor = PolicyActor(models["policy"], info["window"], iid, indicator=1, guidance=guidance)
    policy = make_policy_module(models["policy"], info["window"], iid, indicator=1, guidance=guidance)
    def loop_play(part):
        return sequential(gym_env, actor, part)

    def torchrl_play(part):  # TorchRL's env.rollout with the TensorDict module, in this process
        return [(e.success, e.steps) for e in collect_episodes(gym_env, policy, part, workers=1, frames=False)]

    profile = {} if not args.profile else {
        "loop": call_profile(loop_play, seeds[:args.profile]), "torchrl": call_profile(torchrl_play, seeds[:args.profile])}
    paths = ("loop", "coll", "alone", "alone_torchrl")
    out = {p: [] for p in paths}
    wall, cpu = dict.fromkeys(paths, 0.0), dict.fromkeys(paths, 0.0)
    for r in range(args.rounds):
        part = seeds[r * len(seeds) // args.rounds:(r + 1) * len(seeds) // args.rounds]
        for path in (paths if r % 2 == 0 else paths[::-1]):
            t0, c0 = time.perf_counter(), os.times()
            if path == "loop":
                out[path] += loop_play(part)
            elif path == "alone":
                out[path] += independent(loop_play, part, args.workers)
            elif path == "alone_torchrl":
                out[path] += independent(torchrl_play, part, args.workers)
            else:
                out[path] += collect_episodes(env, policy, part, workers=args.workers, frames=False)
            wall[path] += time.perf_counter() - t0
            cpu[path] += _cpu(c0, os.times())
    loop, collected, alone = out["loop"], out["coll"], out["alone"]
    t_loop, t_coll, t_alone, t_alone_trl = wall["loop"], wall["coll"], wall["alone"], wall["alone_torchrl"]

    same = [(e.success, e.steps) == ref for e, ref in zip(collected, loop, strict=True)]
    steps = sum(n for _, n in loop)
    result = {"task": args.task, "robot": args.robot, "episodes": args.episodes, "first_seed": args.seed,
              "guidance": guidance, "workers": args.workers, "rounds": args.rounds, "steps": steps,
              "sequential_s": round(t_loop, 1), "collectors_s": round(t_coll, 1), "ratio": round(t_loop / t_coll, 2),
              # the same seeds in W independent forked loops: what the machine's W cores give at best
              "independent_s": round(t_alone, 1), "machine_ratio": round(t_loop / t_alone, 2),
              "collectors_vs_machine": round(t_alone / t_coll, 2),
              "same_independent": [tuple(x) for x in alone] == loop,
              # W forked processes each running TorchRL's env.rollout with the module: the collectors without
              # their workers' machinery (batches, queues, weight sync), to tell where the collectors' cost lies
              "independent_torchrl_s": round(t_alone_trl, 1), "independent_torchrl_ratio": round(t_loop / t_alone_trl, 2),
              "same_independent_torchrl": [tuple(x) for x in out["alone_torchrl"]] == loop,
              "independent_cpu_s": round(cpu["alone"], 1), "independent_torchrl_cpu_s": round(cpu["alone_torchrl"], 1),
              # CPU seconds this process and its workers used: on a machine other jobs share, wall time shows
              # the cores we got, CPU time what the work cost
              "sequential_cpu_s": round(cpu["loop"], 1), "collectors_cpu_s": round(cpu["coll"], 1),
              "successes_sequential": sum(s for s, _ in loop), "successes_collectors": sum(e.success for e in collected),
              "same_per_seed": all(same), "differing_seeds": [s for s, ok in zip(seeds, same) if not ok],
              "load_average": [round(x, 2) for x in os.getloadavg()], **({"profile": profile} if profile else {})}
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
