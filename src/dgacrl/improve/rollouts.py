"""Robot rollouts of a policy module (or a scripted expert), collected by TorchRL, in the episode format."""

from __future__ import annotations

from dgacrl.data.episode import episode_from_frames, make_meta
from dgacrl.eval.collect import RolloutEnv, collect_episodes
from dgacrl.eval.policy_actor import PolicyActor
from dgacrl.eval.policy_module import DeployedPolicy, make_policy_module
from dgacrl.eval.stats import RolloutStats
from dgacrl.seeds import EVAL_SEED_BASE

__all__ = ["EVAL_SEED_BASE", "make_actor", "make_policy", "record"]


def make_actor(policy, info: dict, instruction: str, guidance: float = 1.0, indicator: int = 1, seed: int = 0,
               execute: int | None = None) -> PolicyActor:
    """The step-by-step actor (snapshot / restore between steps: the probe, DGAC's simulator scorers) of
    ``policy`` (from a bundle ``info``) on ``instruction`` with indicator I and CFG ``guidance``."""
    return PolicyActor(policy, info["window"], info["vocab"].id(instruction), execute=execute,
                       indicator=indicator, guidance=guidance, seed=seed)


def make_policy(policy, info: dict, instruction: str, guidance: float = 1.0, indicator: int = 1,
                execute: int | None = None) -> DeployedPolicy:
    """The deployed TensorDict module (``make_policy_module``) of ``policy`` from a bundle ``info``."""
    return make_policy_module(policy, info["window"], info["vocab"].id(instruction), execute=execute,
                              indicator=indicator, guidance=guidance)


def record(env: RolloutEnv, policy, seeds: list[int], source: str, desc: str = "", extra_meta: dict | None = None,
           keep: str = "all", workers: int | None = None, frames: bool = True) -> tuple[list, RolloutStats]:
    """One episode per seed with ``policy`` (a TensorDict module; ``collect_episodes`` over ``workers``);
    returns episodes ``[(TensorDict [T], meta)]`` (``keep``: "all" or "success"; none with ``frames=False``)
    and their statistics. Invalid (unstable) episodes are counted and dropped."""
    if keep not in ("all", "success"):
        raise ValueError(f"keep must be 'all' or 'success', got {keep!r}.")
    collected = collect_episodes(env, policy, seeds, workers=workers, frames=frames, desc=desc)
    stats = RolloutStats()
    episodes = []
    base = env.gym().unwrapped if frames else None
    K, T_cam = base.camera_matrices(120, 160) if frames else (None, None)
    for ep in collected:
        stats.episodes += 1
        if ep.invalid:
            stats.invalid += 1
            continue
        stats.successes += int(ep.success)
        stats.steps.append(ep.steps)
        if not frames or (keep == "success" and not ep.success):
            continue
        meta = make_meta(ep.steps + 1, ep.success, base.instruction, base.task.name, base.embodiment.name,
                         base.control_dt, K, source=source, seed=ep.seed, **(extra_meta or {}))
        episodes.append((episode_from_frames(ep.frames, T_cam), meta))
    if base is not None:
        base.close()
    return episodes, stats
