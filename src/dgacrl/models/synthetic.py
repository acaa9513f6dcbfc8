"""Synthetic training windows that follow the batch contract of ``keys`` ("Training windows").

For shape tests, benchmarks and smoke runs of the models and their losses without simulated data. Values
are plausible in scale (positions ~0.5 m, small motions, closures in [0, 1]) but carry no task structure.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict

from dgacrl import keys
from dgacrl.models.config import DataShapes


def synthetic_windows(
    shapes: DataShapes, batch: int, seed: int = 0, n_real_tokens: int | None = None
) -> TensorDict:
    """A ``[batch]`` TensorDict with every key of the window contract (and ``next``) at ``shapes``.

    The first ``n_real_tokens`` (default ``max(1, Lz - 2)``) tokens of each frame are real, the rest padding.
    ``instruction_id`` is drawn from ``vocab_size`` (0 if none), ``lang`` is present when ``lang_dim > 0``.
    """
    g = torch.Generator().manual_seed(seed)
    B, Hp, H, Lz, D, Lp, A = (batch, shapes.history, shapes.chunk, shapes.max_tokens, shapes.token_dim,
                              shapes.n_points, shapes.action_dim)
    r = lambda *s: torch.randn(*s, generator=g)
    n_real = max(1, Lz - 2) if n_real_tokens is None else n_real_tokens
    tmask = torch.zeros(B, Lz, dtype=torch.bool)
    tmask[:, :n_real] = True

    def tokens(*lead):
        return 0.3 * r(*lead, Lz, D) * tmask.reshape(B, *([1] * (len(lead) - 1)), Lz, 1)

    def track(length):  # [B, Lp, length, 3] smooth point tracks around 0.5 m
        return 0.5 + 0.1 * r(B, Lp, 1, 3) + torch.cumsum(0.005 * r(B, Lp, length, 3), dim=2)

    tracks = track(Hp + H)
    points, future_points = tracks[:, :, :Hp], tracks[:, :, H : H + Hp]
    wrist = 0.5 + torch.cumsum(0.01 * r(B, Hp + H + 1, A), dim=1)
    wrist[..., 9::10] = torch.rand(B, Hp + H + 1, 2, generator=g)  # closures
    hist_tokens = tokens(B, Hp)
    z_t = hist_tokens[:, -1]
    td = TensorDict({
        keys.HIST_TOKENS: hist_tokens,
        keys.HIST_TOKEN_MASK: tmask[:, None].expand(B, Hp, Lz).clone(),
        keys.HIST_WRIST: wrist[:, :Hp],
        keys.TOKENS: z_t,
        keys.TOKEN_MASK: tmask,
        keys.POINTS: points,
        keys.POINT_VISIBLE: torch.rand(B, Lp, Hp, generator=g) > 0.05,
        keys.WRIST: wrist[:, Hp - 1],
        keys.ACTION_CHUNK: wrist[:, Hp : Hp + H],
        keys.ACTION_MASK: torch.ones(B, H, dtype=torch.bool),
        keys.FUTURE_TOKENS: z_t + 0.05 * r(B, Lz, D) * tmask[..., None],
        keys.FUTURE_POINTS: future_points,
        keys.INSTRUCTION_ID: torch.randint(0, max(1, shapes.vocab_size), (B,), generator=g),
        keys.INDICATOR: torch.randint(0, 3, (B,), generator=g),
        keys.VALUE_TARGET: torch.rand(B, generator=g) * 2 - 1,
        keys.REWARD: torch.zeros(B),
        keys.DONE: torch.zeros(B, dtype=torch.bool),
        keys.NEXT: {
            keys.TOKENS: z_t + 0.01 * r(B, Lz, D) * tmask[..., None],
            keys.TOKEN_MASK: tmask.clone(),
            keys.POINTS: tracks[:, :, 1 : Hp + 1],
            keys.POINT_VISIBLE: torch.ones(B, Lp, Hp, dtype=torch.bool),
            keys.WRIST: wrist[:, Hp],
        },
    }, batch_size=[B])
    if shapes.lang_dim > 0:
        td[keys.LANG] = r(B, shapes.lang_dim)
    return td
