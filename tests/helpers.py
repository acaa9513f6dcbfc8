"""Shared helpers for tests (module-level so spawned TorchRL workers can import them)."""

from __future__ import annotations

import numpy as np

from dgacrl.envs.embodiments.base import top_down_rotation
from dgacrl.geometry import pack_action_np, pack_hand_np


def pose_action(pos, yaw: float = 0.0, closure: float = 0.0) -> np.ndarray:
    """A 20-D action commanding a top-down grasp frame at ``pos``."""
    return pack_action_np([pack_hand_np(np.asarray(pos, float), top_down_rotation(yaw), closure)]).astype(
        np.float32)


def make_hand_box():
    from dgacrl.envs import make_torchrl_env

    return make_torchrl_env("box", "hand")


def record_box_episodes(root, n: int, embodiment: str = "hand", noise: float = 0.0, seed: int = 0,
                        max_steps: int = 120, start_index: int = 0) -> list:
    """Record ``n`` expert episodes of Box into ``root`` in the on-disk format (test data)."""
    from dgacrl.data.episode import episode_from_steps, make_meta, save_episode
    from dgacrl.envs import make_env
    from dgacrl.experts import make_expert

    env = make_env("box", embodiment, task_kwargs={"max_steps": max_steps})
    expert = make_expert(env, noise=noise, seed=seed)
    paths = []
    for i in range(n):
        obs, _ = env.reset(seed=seed + i)
        expert.reset()
        frames, actions, rewards = [obs], [], []
        done = False
        while not done:
            a = expert.act(obs)
            obs, r, term, trunc, info = env.step(a)
            actions.append(a)
            rewards.append(0.0)
            frames.append(obs)
            done = term or trunc
        actions.append(actions[-1])
        rewards.append(r)
        K, T = env.camera_matrices(120, 160)
        td = episode_from_steps(frames, actions, rewards, T)
        meta = make_meta(len(frames), bool(info["success"]), env.instruction, "box", embodiment,
                         env.control_dt, K, source="test", seed=seed + i)
        paths.append(save_episode(root, start_index + i, td, meta))
    env.close()
    return paths


def expert_episode(env, expert, seed: int) -> dict:
    """Run ``expert`` for one episode from ``env.reset(seed)``. Returns ``info`` and ``reward`` of the last
    step, ``subgoals`` (the distinct ``info["subgoal"]`` values in the order they appeared), ``actions``
    ``[T, 20]`` and ``phases`` (the expert's phase name at each action)."""
    from dgacrl import keys

    obs, info = env.reset(seed=seed)
    expert.reset()
    subgoals, actions, phases, done, reward = [int(info[keys.SUBGOAL])], [], [], False, 0.0
    while not done:
        phases.append(expert.phase_name)
        actions.append(expert.act(obs))
        obs, reward, term, trunc, info = env.step(actions[-1])
        if int(info[keys.SUBGOAL]) != subgoals[-1]:
            subgoals.append(int(info[keys.SUBGOAL]))
        done = term or trunc
    return {"info": info, "reward": reward, "subgoals": subgoals, "actions": np.array(actions), "phases": phases}
