"""Tiny synthetic episodes in the on-disk episode format (data/episode.py SCHEMA), sized for tests/model_helpers.TINY."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict

from dgacrl import keys
from dgacrl.data.episode import make_meta

INSTRUCTION = "put the cube in the box"


def synthetic_episode(T: int, success: bool, seed: int = 0, source: str = "demo", n_tokens: int = 3,
                      token_dim: int = 5, n_points: int = 8, wrist0=None) -> tuple[TensorDict, dict]:
    """(TensorDict [T], meta) with random observations and the sparse terminal reward r_T = +-1 on the last
    frame; ``wrist0`` sets ``wrist_state[:, 0]`` (what the stub value functions of the tests read)."""
    g = torch.Generator().manual_seed(seed)
    td = TensorDict({
        keys.TOKENS: torch.randn(T, n_tokens, token_dim, generator=g),
        keys.TOKEN_MASK: torch.rand(T, n_tokens, generator=g) > 0.2,
        keys.TRACKS: torch.randn(T, n_points, 3, generator=g),
        keys.TRACK_VISIBLE: torch.rand(T, n_points, generator=g) > 0.1,
        keys.WRIST: torch.randn(T, 20, generator=g),
        keys.ACTION: torch.randn(T, 20, generator=g),
        keys.REWARD: torch.zeros(T),
        keys.CAM_EXTRINSICS: torch.eye(4).expand(T, 4, 4).clone(),
    }, batch_size=[T])
    td[keys.REWARD][-1] = 1.0 if success else -1.0
    if wrist0 is not None:
        td[keys.WRIST][:, 0] = torch.as_tensor(wrist0, dtype=torch.float32)
    meta = make_meta(T, success, INSTRUCTION, "box", "hand", 0.1, np.eye(3), source=source, seed=seed)
    return td, meta
