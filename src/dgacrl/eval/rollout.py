"""Closed-loop rollouts of any policy (``act(obs) -> [20]``) with success statistics and videos."""

from __future__ import annotations

import os
from collections.abc import Callable

import numpy as np

from dgacrl import keys
from dgacrl.eval.stats import RolloutStats


def run_episode(env, act: Callable[[dict], np.ndarray], seed: int, reset: Callable[[], None] | None = None,
                frames: list | None = None, frame_size: tuple[int, int] = (120, 160)) -> dict:
    """One episode from ``env.reset(seed=seed)``; returns the final ``info`` plus ``steps``.
    With ``frames`` (a list) head-camera RGB frames are appended to it."""
    obs, info = env.reset(seed=seed)
    if reset is not None:
        reset()
    steps = 0
    base = env.unwrapped
    while True:
        if frames is not None:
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
    """Run ``episodes`` episodes on seeds ``seed, seed + 1, ...``."""
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes=}")
    stats = RolloutStats()
    for i in range(episodes):
        info = run_episode(env, act, seed + i, reset=reset)
        stats.episodes += 1
        stats.successes += int(bool(info[keys.SUCCESS]))
        stats.invalid += int(bool(info[keys.INVALID]))
        stats.steps.append(info["steps"])
        if progress is not None:
            progress(i, stats)
    return stats


def write_video(frames: list[np.ndarray], path: str, fps: int = 10) -> str:
    """Write RGB frames ``[h, w, 3]`` as an animated GIF (Pillow; no ffmpeg needed). Returns the path."""
    import imageio.v2 as imageio

    if not frames:
        raise ValueError("No frames to write.")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    imageio.mimsave(path, [np.asarray(f, dtype=np.uint8) for f in frames], duration=1.0 / fps, loop=0)
    return path
