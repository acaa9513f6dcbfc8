"""Control steps/s of each env vs. the raw ``mj_step`` throughput of the same model and substeps.

The expert's actions are recorded first; then (1) the env replays them (controller + observation +
task evaluation + physics) and (2) the bare physics replays the recorded controls/mocap targets with
``mj_step(model, data, n_substeps)``. Both follow the same trajectory, so the ratio measures exactly
what the env adds on top of the physics. Goal: ratio >= 0.5.

    python tools/bench_env.py [--episodes 5] [--pairs box:franka box:hand | suite]

``--pairs suite`` benchmarks every (task, embodiment) pair of the paper's task suite.
"""

from __future__ import annotations

import argparse
import time

import mujoco


def bench_pair(task: str, embodiment: str, episodes: int, seed: int = 0) -> dict:
    from dgacrl.envs import make_env
    from dgacrl.experts import make_expert

    env = make_env(task, embodiment)
    expert = make_expert(env, noise=0.0, seed=seed)
    recorded = []
    for ep in range(episodes):  # 0) record the expert's actions
        obs, _ = env.reset(seed=seed + ep)
        expert.reset()
        actions, done = [], False
        while not done:
            actions.append(expert.act(obs))
            obs, _, term, trunc, _ = env.step(actions[-1])
            done = term or trunc
        recorded.append(actions)

    m, d = env.model, env.data
    controls, env_time, steps = [], 0.0, 0
    for ep, actions in enumerate(recorded):  # 1) env replay
        env.reset(seed=seed + ep)
        ctrl_ep = []
        t0 = time.perf_counter()
        for a in actions:
            env.step(a)
            ctrl_ep.append((d.ctrl.copy(), d.mocap_pos.copy(), d.mocap_quat.copy()))
        env_time += time.perf_counter() - t0
        steps += len(actions)
        controls.append(ctrl_ep)

    raw_time = 0.0
    for ep, ctrl_ep in enumerate(controls):  # 2) bare physics replay of the same controls
        env.reset(seed=seed + ep)
        t0 = time.perf_counter()
        for ctrl, mpos, mquat in ctrl_ep:
            d.ctrl[:] = ctrl
            d.mocap_pos[:] = mpos
            d.mocap_quat[:] = mquat
            mujoco.mj_step(m, d, env.n_substeps)
        raw_time += time.perf_counter() - t0
    env.close()
    env_sps, raw_sps = steps / env_time, steps / raw_time
    return {"pair": f"{task}:{embodiment}", "steps": steps, "n_substeps": env.n_substeps,
            "env_steps_per_s": env_sps, "raw_steps_per_s": raw_sps,
            "raw_mj_step_per_s": raw_sps * env.n_substeps, "ratio": env_sps / raw_sps}


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--pairs", nargs="+", default=["box:franka", "box:hand"])
    args = parser.parse_args(argv)
    if args.pairs == ["suite"]:
        from dgacrl.config import ExpertSuccessConfig

        pairs = ExpertSuccessConfig(tasks=["suite"]).cells()
    else:
        pairs = [tuple(p.split(":")) for p in args.pairs]
    rows = [bench_pair(task, emb, episodes=args.episodes) for task, emb in pairs]
    print(f"{'env':<22}{'steps':>7}{'substeps':>9}{'env steps/s':>13}{'raw steps/s':>13}"
          f"{'raw mj_step/s':>15}{'ratio':>7}")
    for r in rows:
        print(f"{r['pair']:<22}{r['steps']:>7}{r['n_substeps']:>9}{r['env_steps_per_s']:>13.0f}"
              f"{r['raw_steps_per_s']:>13.0f}{r['raw_mj_step_per_s']:>15.0f}{r['ratio']:>7.2f}")
    return rows


if __name__ == "__main__":
    main()
