"""Jobs that run the scripted experts: the demo main job and the expert-success table."""

from __future__ import annotations

import json
import logging
import os

from tqdm import tqdm

from dgacrl.config import DemoConfig, ExpertSuccessConfig
from dgacrl.eval.rollout import RolloutStats, evaluate, run_episode, write_video

logger = logging.getLogger(__name__)


def _evaluate_expert(task: str, embodiment: str, noise: float, episodes: int, seed: int,
                     desc: str) -> RolloutStats:
    from dgacrl.envs import make_env
    from dgacrl.experts import make_expert

    env = make_env(task, embodiment)
    expert = make_expert(env, noise=noise, seed=seed)
    bar = tqdm(total=episodes, desc=desc, leave=False, dynamic_ncols=True)

    def progress(i, stats):
        bar.update(1)
        bar.set_postfix(success=f"{stats.successes}/{stats.episodes}")

    stats = evaluate(env, expert.act, episodes, seed, reset=expert.reset, progress=progress)
    bar.close()
    env.close()
    return stats


def run_demo(cfg: DemoConfig) -> dict:
    """Expert success per embodiment and one rollout video each; writes ``out/demo.json``."""
    from dgacrl.envs import make_env
    from dgacrl.experts import make_expert

    cfg.validate()
    os.makedirs(cfg.out, exist_ok=True)
    results = {}
    for emb in cfg.embodiments:
        stats = _evaluate_expert(cfg.task, emb, cfg.noise, cfg.episodes, cfg.seed, f"{cfg.task}/{emb}")
        results[emb] = stats.as_dict()
        lo, hi = stats.ci95
        logger.info(f"[demo] expert on {cfg.task}/{emb}: success {stats.successes}/{stats.episodes} = "
                    f"{stats.success_rate:.0%} (95% CI {lo:.0%}-{hi:.0%})")
        if cfg.video:
            env = make_env(cfg.task, emb)
            expert = make_expert(env, noise=cfg.noise, seed=cfg.seed)
            frames: list = []
            run_episode(env, expert.act, cfg.seed, reset=expert.reset, frames=frames)
            path = write_video(frames, os.path.join(cfg.out, f"rollout_{cfg.task}_{emb}.gif"))
            env.close()
            results[emb]["video"] = path
            logger.info(f"[demo] video: {path}")
    with open(os.path.join(cfg.out, "demo.json"), "w") as f:
        json.dump({"task": cfg.task, "noise": cfg.noise, "results": results}, f, indent=2)
    return results


def run_expert_success(cfg: ExpertSuccessConfig) -> dict:
    """Success table ((task, embodiment) × noise); printed and written to ``out/expert_success.json``
    as ``table[task][embodiment][noise]`` (the table is the command's output: stdout, not a log message)."""
    cfg.validate()
    os.makedirs(cfg.out, exist_ok=True)
    table: dict[str, dict[str, dict[str, dict]]] = {}
    for task, emb in cfg.cells():
        row = table.setdefault(task, {}).setdefault(emb, {})
        for noise in cfg.noise_levels:
            row[str(noise)] = _evaluate_expert(task, emb, noise, cfg.episodes, cfg.seed,
                                               f"{task}/{emb} noise={noise}").as_dict()
    print(f"Expert success, {cfg.episodes} episodes per cell (seeds {cfg.seed}..), 95% Wilson CI")
    print(f"{'task':<12}{'embodiment':<12}" + "".join(f"{'noise ' + str(n):>20}" for n in cfg.noise_levels))
    for task, rows in table.items():
        for emb, row in rows.items():
            cells = [f"{r['success_rate']:.0%} [{r['ci95'][0]:.0%},{r['ci95'][1]:.0%}]"
                     for r in (row[str(n)] for n in cfg.noise_levels)]
            print(f"{task:<12}{emb:<12}" + "".join(f"{c:>20}" for c in cells))
    with open(os.path.join(cfg.out, "expert_success.json"), "w") as f:
        json.dump({"episodes": cfg.episodes, "seed": cfg.seed, "table": table}, f, indent=2)
    return table
