"""World-state tokens ``o_t = [z_t, P_t] -> [B, Lz + Lp/g, W]`` (paper Sec. "Embodiment-Agnostic Representations").

Shared by the dynamics model (history / conditioning tokens) and the value model (state tokens):

- each semantic token ``z_t[i]`` (``[D]``, normalized per dimension) is linearly projected to one token;
- point trajectories are *patchified*: ``g = points_per_token`` consecutive points' trajectories form one
  token (``patchify_points``). Per point and frame the features are the normalized position, the
  normalized motion relative to the point's position at t (``P[:, k] - P[:, -1]``) and the visibility bit,
  so a token is ``g * H' * 7`` numbers, linearly projected. In simulation consecutive points lie on the
  same prop (``envs/observation.py`` samples them prop by prop).

Positional embeddings are added by the models (they share them between groups).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from dgacrl.models.layers import Normalizer

POINT_FEATURES = 7  # normalized position (3), normalized motion w.r.t. time t (3), visible (1)


def patchify_points(x: Tensor, g: int) -> Tensor:
    """``[B, Lp, H', C] -> [B, Lp/g, g * H' * C]``: ``g`` consecutive points per token."""
    B, Lp, Hp, C = x.shape
    if Lp % g:
        raise ValueError(f"points_per_token={g} does not divide Lp={Lp}")
    return x.reshape(B, Lp // g, g * Hp * C)


def unpatchify_points(y: Tensor, g: int, history: int, channels: int = 3) -> Tensor:
    """``[B, Lp/g, g * H' * C] -> [B, Lp, H', C]`` (inverse of ``patchify_points``)."""
    B, Np, _ = y.shape
    return y.reshape(B, Np * g, history, channels)


class StateTokenizer(nn.Module):
    """``z [B, Lz, D], z_mask [B, Lz], P [B, Lp, H', 3], visible [B, Lp, H'] -> x [B, Lz+Np, W], mask [B, Lz+Np]``.

    ``Np = Lp / points_per_token``; point tokens are always valid (visibility is a feature). Call ``fit``
    on representative data so the inputs are normalized (positions in metres, tokens of mixed scales).
    """

    def __init__(self, token_dim: int, n_points: int, history: int, points_per_token: int, width: int):
        super().__init__()
        self.g, self.history = points_per_token, history
        self.n_point_tokens = n_points // points_per_token
        self.token_norm = Normalizer(token_dim)
        self.point_norm = Normalizer(3)
        self.motion_norm = Normalizer(3)
        self.z_proj = nn.Linear(token_dim, width)
        self.p_proj = nn.Linear(points_per_token * history * POINT_FEATURES, width)

    def fit(self, tokens: Tensor, token_mask: Tensor, points: Tensor) -> None:
        """Fit the input normalizers on ``tokens [..., Lz, D]`` (real ones) and ``points [..., Lp, H', 3]``."""
        self.token_norm.fit(tokens, token_mask)
        self.point_norm.fit(points)
        self.motion_norm.fit(points - points[..., -1:, :])

    def point_features(self, points: Tensor, visible: Tensor) -> Tensor:
        """``[B, Lp, H', 3], [B, Lp, H'] -> [B, Lp, H', 7]``."""
        pos = self.point_norm.normalize(points)
        motion = self.motion_norm.normalize(points - points[..., -1:, :])
        return torch.cat([pos, motion, visible[..., None].to(pos.dtype)], dim=-1)

    def forward(self, tokens: Tensor, token_mask: Tensor, points: Tensor, visible: Tensor) -> tuple[Tensor, Tensor]:
        z = self.z_proj(self.token_norm.normalize(tokens))
        p = self.p_proj(patchify_points(self.point_features(points, visible), self.g))
        mask = torch.cat([token_mask.to(torch.bool), token_mask.new_ones(p.shape[:2], dtype=torch.bool)], dim=1)
        return torch.cat([z, p], dim=1), mask
