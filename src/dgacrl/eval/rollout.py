"""Closed-loop rollouts of a step-by-step policy (``act(obs) -> [20]``): success statistics (through TorchRL,
``eval/collect.py``) and, for videos, single episodes with head-camera frames."""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np

from dgacrl.eval.stats import RolloutStats


def run_episode(env, act: Callable[[dict], np.ndarray], seed: int, reset: Callable[[], None] | None = None,
                frames: list | None = None, frame_size: tuple[int, int] = (120, 160), frame_every: int = 1) -> dict:
    """One episode from ``env.reset(seed=seed)`` stepping the gymnasium env directly (videos; the sequential
    baseline of ``tools/bench_rollouts.py``); returns the final ``info`` plus ``steps``. With ``frames`` (a list)
    head-camera RGB frames are appended to it, one every ``frame_every`` steps and the last (rendering costs more
    than the step)."""
    obs, info = env.reset(seed=seed)
    if reset is not None:
        reset()
    steps = 0
    base = env.unwrapped
    while True:
        if frames is not None and steps % frame_every == 0:
            frames.append(base.render_camera(*frame_size))
        obs, _, terminated, truncated, info = env.step(act(obs))
        steps += 1
        if terminated or truncated:
            if frames is not None:
                frames.append(base.render_camera(*frame_size))
            return {**info, "steps": steps}


def evaluate(env, act: Callable[[dict], np.ndarray], episodes: int, seed: int,
             reset: Callable[[], None] | None = None, progress: Callable[[int, RolloutStats], None] | None = None
             ) -> RolloutStats:
    """Run ``episodes`` episodes on seeds ``seed, seed + 1, ...`` of the gymnasium ``env`` through TorchRL in this
    process (``collect_episodes``; ``act`` / ``reset`` as a ``StepActorModule``, so a scripted expert carries its
    generator from episode to episode); ``progress(i, stats)`` after each."""
    from dgacrl.eval.collect import collect_episodes
    from dgacrl.eval.policy_module import StepActorModule

    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes=}")
    stats = RolloutStats()

    def count(ep) -> None:
        stats.episodes += 1
        stats.successes += int(ep.success)
        stats.invalid += int(ep.invalid)
        stats.steps.append(ep.steps)
        if progress is not None:
            progress(stats.episodes - 1, stats)

    collect_episodes(env, StepActorModule(act, reset), list(range(seed, seed + episodes)), workers=1, frames=False,
                     on_episode=count)
    return stats


def write_video(frames: list[np.ndarray], path: str, fps: int = 10) -> str:
    """Write RGB frames ``[h, w, 3]`` as an animated GIF (Pillow; no ffmpeg needed). Returns the path."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("No frames to write.")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    imageio.mimsave(path, [np.asarray(f, dtype=np.uint8) for f in frames], duration=1.0 / fps, loop=0)
    return path
