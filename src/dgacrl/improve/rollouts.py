"""Robot rollouts of a flow policy (or a scripted expert), recorded in the episode format."""

from __future__ import annotations

from tqdm import tqdm

from dgacrl import keys
from dgacrl.data.episode import episode_from_steps, make_meta
from dgacrl.eval.policy_actor import PolicyActor
from dgacrl.eval.rollout import RolloutStats
from dgacrl.experts.human_recorder import rollout

#: seeds of env resets: everything used to train or tune stays below this; evaluation starts at it
EVAL_SEED_BASE = 1_000_000


def make_actor(policy, info: dict, instruction: str, guidance: float = 1.0, indicator: int = 1, seed: int = 0,
               execute: int | None = None) -> PolicyActor:
    """Deploy ``policy`` (from a bundle ``info``) on ``instruction`` with indicator I and CFG ``guidance``."""
    return PolicyActor(policy, info["window"], info["vocab"].id(instruction), execute=execute,
                       indicator=indicator, guidance=guidance, seed=seed)


def record(env, act, reset, seeds: list[int], source: str, desc: str = "", extra_meta: dict | None = None,
           keep: str = "all") -> tuple[list, RolloutStats]:
    """Run one episode per seed with ``act``; returns episodes ``[(TensorDict [T], meta)]`` (``keep``:
    "all" or "success") and their statistics. Invalid (unstable) episodes are counted and dropped."""
    base = env.unwrapped
    K, T_cam = base.camera_matrices(120, 160)
    episodes, stats = [], RolloutStats()
    for seed in tqdm(seeds, desc=desc, leave=False, dynamic_ncols=True, disable=not desc):
        reset()
        r = rollout(env, _Act(act), seed)
        stats.episodes += 1
        if r is None:
            stats.invalid += 1
            continue
        success = bool(r["info"][keys.SUCCESS])
        stats.successes += int(success)
        stats.steps.append(len(r["frames"]) - 1)
        if keep == "success" and not success:
            continue
        td = episode_from_steps(r["frames"], r["actions"], r["rewards"], T_cam)
        meta = make_meta(len(r["frames"]), success, base.instruction, base.task.name, base.embodiment.name,
                         base.control_dt, K, source=source, seed=int(seed), **(extra_meta or {}))
        episodes.append((td, meta))
    return episodes, stats


class _Act:
    """Adapter: ``rollout`` calls ``.act(obs)``."""

    def __init__(self, fn):
        self.act = fn
