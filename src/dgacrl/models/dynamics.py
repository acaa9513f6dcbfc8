"""CDiT dynamics model f_phi (paper Eq. modeling_action_dynamics_value; Appendix "Network Architecture").

``o_hat_{t+H-1} = f_phi(o_{t-H'+1:t}, a_{t:t+H-1}; m_t^f)`` with ``o = [z, P]``, trained with x-prediction flow
matching (Eq. humanpretrain). Architecture after CDiT (Bar et al., Navigation World Models) and DiT:

- **noisy future tokens** (self-attention stream, ``Lz + Lp/g`` tokens): the noisy future visual tokens
  ``z^tau [Lz, D]`` (one token each) and the noisy future point trajectories ``P^tau [Lp, H', 3]``
  patchified (``g = points_per_token`` points per token), linearly projected;
- **conditioning sequence** (cross-attention memory): history tokens (``z_t`` and ``P_t`` through
  ``StateTokenizer``), the language token, and the action tokens ``a_{t:t+H-1}`` (normalized, MLP-embedded);
- with ``relative_actions`` (sim default; docs/deviations.md) each noisy future token also receives the
  chunk's hand positions relative to its own object (object tokens: the token position at t; point
  tokens: the centroid of the group at t) and the closures, ``[H, 2 hands, 3 + 1]`` normalized and
  MLP-embedded (``relative_action_features``): whether and when the hand reaches *this* object is then in
  the token's input, the per-object information that makes contact learnable at small scale;
- learnable absolute positional embeddings on all four groups; a future token and the history token of
  the same object / point group share their positional embedding (plus a learned group embedding), so a
  prediction can find "its" current state by attention;
- each layer: self-attention over the future tokens, cross-attention to the conditioning sequence, MLP;
  the flow time is a global vector modulating the three sub-layers through adaLN-Zero; a DiT final layer.

**Target parameterization.** The network predicts the clean future as a *displacement* from the last
observed frame: ``dz = z_{t+H-1} - z_t`` and ``dP = P_{t+H-1} - P_t[:, -1]`` (each future trajectory frame
relative to the point's position at t), each normalized per dimension (``dz_normalizer``,
``dp_normalizer`` over ``[H', 3]``). Static props then have target 0, and constant token dimensions
(category, extent) are reproduced exactly. ``predict`` returns absolute positions/tokens.

**Only the unobserved future is predicted.** The future trajectory ``P_{t+H-1}`` spans frames
``t+H-H' .. t+H-1``; those up to t are in the history already (``observed_frames``). They enter the
denoiser clean, from the history (inpainting), are left out of the point loss, and ``predict`` returns
them as observed.

Loss (paper "Training Details"): separate terms for points and visual tokens, the visual one weighted by
``visual_weight`` (paper 100): ``loss_dynamics = loss_points + loss_visual`` with
``loss_visual = visual_weight * mse_visual``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from dgacrl import keys
from dgacrl.models import flow
from dgacrl.models.config import DynamicsConfig
from dgacrl.models.language import LanguageEmbedding
from dgacrl.models.layers import (
    MLP,
    AdaLNFinal,
    LearnedPositions,
    Normalizer,
    TimestepEmbedder,
    TransformerBlock,
    init_linear,
)
from dgacrl.models.state import StateTokenizer, patchify_points, unpatchify_points


#: per chunk step: 2 hands x (position relative to the anchor (3) + closure (1))
RELATIVE_FEATURES = 8


def relative_action_features(action_chunk: Tensor, anchors: Tensor) -> Tensor:
    """``a_{t:t+H-1} [B, H, 20], anchors [B, L, 3] -> [B, L, H * 8]``: for every anchor (an object's position
    at t) and chunk step, each hand's commanded position minus the anchor, and its closure."""
    B, H, _ = action_chunk.shape
    hands = action_chunk.reshape(B, H, 2, 10)
    rel = hands[:, None, ..., :3] - anchors[:, :, None, None, :]  # [B, L, H, 2, 3]
    closure = hands[:, None, ..., 9:10].expand(-1, anchors.shape[1], -1, -1, -1)  # [B, L, H, 2, 1]
    return torch.cat([rel, closure], dim=-1).flatten(2)


def object_anchors(tokens: Tensor, points: Tensor, g: int) -> tuple[Tensor, Tensor]:
    """Where each object is at t: ``z [..., Lz, D], P [..., Lp, H', 3]`` -> token positions ``[..., Lz, 3]`` and
    the centroids of the ``g``-point groups of the current frame ``[..., Lp / g, 3]``."""
    p_t = points[..., -1, :]
    return tokens[..., :3], p_t.reshape(*p_t.shape[:-2], -1, g, 3).mean(-2)


def masked_mse(x_hat: Tensor, x: Tensor, mask: Tensor) -> Tensor:
    """``[B, L, ...] x2, mask [B, L] -> [B]``: mean squared error over the valid tokens of each sample."""
    sq = (x_hat - x).square().flatten(2).mean(-1)  # [B, L]
    m = mask.to(sq.dtype)
    return (sq * m).sum(1) / m.sum(1).clamp_min(1)


class CDiTDynamics(nn.Module):
    """CDiT flow dynamics: ``loss(td)`` for training, ``predict(td, a [B, N, H, 20])`` for DGAC."""

    def __init__(self, cfg: DynamicsConfig):
        super().__init__()
        self.cfg = cfg
        s, W, g = cfg.shapes, cfg.width, cfg.points_per_token
        self.g, self.Lz, self.D, self.Lp, self.Hp = g, s.max_tokens, s.token_dim, s.n_points, s.history
        self.Np = s.n_points // g
        # normalizers: history inputs (inside the tokenizer), actions, displacement targets
        self.history = StateTokenizer(s.token_dim, s.n_points, s.history, g, W)
        self.action_normalizer = Normalizer(s.action_dim)
        self.dz_normalizer = Normalizer(s.token_dim)
        self.dp_normalizer = Normalizer((s.history, 3))
        # conditioning sequence: history (Lz + Np) | language (0/1) | actions (H)
        self.language = LanguageEmbedding(W, s.vocab_size, s.lang_dim)
        self.action_embed = MLP(s.action_dim, W, W)
        if cfg.relative_actions:  # per-token object-relative action features (module docstring)
            n_rel = s.chunk * RELATIVE_FEATURES
            self.rel_normalizer = Normalizer(n_rel)
            self.rel_z = MLP(n_rel, W, W)
            self.rel_p = MLP(n_rel, W, W)
        self.pos_z = LearnedPositions(s.max_tokens, W)  # shared by future and history z tokens
        self.pos_p = LearnedPositions(self.Np, W)  # shared by future and history point tokens
        self.group = nn.Parameter(torch.randn(2, W) * 0.02)  # 0: future, 1: history
        self.pos_context = LearnedPositions(1, W)
        self.pos_action = LearnedPositions(s.chunk, W)
        self.memory_norm = nn.LayerNorm(W)
        # noisy future stream
        self.z_in = nn.Linear(s.token_dim, W)
        self.p_in = nn.Linear(g * s.history * 3, W)
        self.time = TimestepEmbedder(W)
        self.blocks = nn.ModuleList([
            TransformerBlock(W, cfg.heads, cfg.mlp_ratio, cfg.dropout, cross_attn=True, adaln=True)
            for _ in range(cfg.layers)
        ])
        self.final_z = AdaLNFinal(W, s.token_dim)
        self.final_p = AdaLNFinal(W, g * s.history * 3)
        init_linear(self)
        for m in self.modules():
            if isinstance(m, (TransformerBlock, AdaLNFinal)):
                m.zero_init()

    # --- normalization -------------------------------------------------------------------------------
    @torch.no_grad()
    def fit_normalizers(self, td: TensorDictBase) -> None:
        """Fit input, action and displacement-target statistics on a batch of training windows."""
        self.history.fit(td[keys.TOKENS], td[keys.TOKEN_MASK], td[keys.POINTS])
        self.action_normalizer.fit(td[keys.ACTION_CHUNK], td.get(keys.ACTION_MASK, None))
        if self.cfg.relative_actions:
            rel_z, _ = self.relative_features(td, td[keys.ACTION_CHUNK])
            self.rel_normalizer.fit(rel_z, td[keys.TOKEN_MASK])
        dz, dp = self.displacement(td, td[keys.FUTURE_TOKENS], td[keys.FUTURE_POINTS])
        self.dz_normalizer.fit(dz, td[keys.TOKEN_MASK])
        self.dp_normalizer.fit(dp)

    @staticmethod
    def displacement(td: TensorDictBase, future_tokens: Tensor, future_points: Tensor) -> tuple[Tensor, Tensor]:
        """Targets ``dz = z_{t+H-1} - z_t [B, Lz, D]`` and ``dP = P_{t+H-1} - P_t[:, -1] [B, Lp, H', 3]``."""
        return future_tokens - td[keys.TOKENS], future_points - td[keys.POINTS][:, :, -1:, :]

    # --- conditioning --------------------------------------------------------------------------------
    def anchors(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        """Where each future token's object is at t: ``z`` tokens ``[B, Lz, 3]``, point groups ``[B, Np, 3]``."""
        return object_anchors(td[keys.TOKENS], td[keys.POINTS], self.g)

    def relative_features(self, td: TensorDictBase, action_chunk: Tensor) -> tuple[Tensor, Tensor]:
        """Object-relative action features of ``action_chunk [B, H, 20]`` (unnormalized): ``[B, Lz, H*8]``
        for the object tokens and ``[B, Np, H*8]`` for the point groups (``relative_action_features``)."""
        a_z, a_p = self.anchors(td)
        return relative_action_features(action_chunk, a_z), relative_action_features(action_chunk, a_p)

    def relative_embeddings(self, td: TensorDictBase, action_chunk: Tensor, repeat: int = 1
                            ) -> tuple[Tensor, Tensor] | None:
        """``[B * repeat, Lz, W], [B * repeat, Np, W]`` added to the noisy future tokens (``action_chunk``
        ``[B * repeat, H, 20]``: ``repeat`` consecutive chunks per state of ``td``), or None without
        ``relative_actions``."""
        if not self.cfg.relative_actions:
            return None
        a_z, a_p = (a.repeat_interleave(repeat, dim=0) for a in self.anchors(td))
        rel_z, rel_p = relative_action_features(action_chunk, a_z), relative_action_features(action_chunk, a_p)
        return self.rel_z(self.rel_normalizer.normalize(rel_z)), self.rel_p(self.rel_normalizer.normalize(rel_p))

    def observed_frames(self, horizon: Tensor) -> Tensor:
        """``horizon [B]`` = (future frame − t) -> ``[B, H']`` bool, True where the future trajectory's frame
        ``t + horizon − H' + 1 + k`` is at or before t, i.e. already in the history."""
        return torch.arange(self.Hp, device=horizon.device)[None] < (self.Hp - horizon)[:, None]

    def known_future(self, td: TensorDictBase, horizon: Tensor) -> tuple[Tensor, Tensor]:
        """The observed part of the future trajectory: ``observed [B, 1, H', 1]`` (bool) and the normalized
        displacement of those frames from the history ``[B, Lp, H', 3]`` (arbitrary where not observed)."""
        P = td[keys.POINTS]
        idx = (torch.arange(self.Hp, device=P.device)[None] + horizon[:, None]).clamp(max=self.Hp - 1)  # [B, H']
        hist = torch.gather(P, 2, idx[:, None, :, None].expand(-1, P.shape[1], -1, 3))
        known = self.dp_normalizer.normalize(hist - P[:, :, -1:, :])
        return self.observed_frames(horizon)[:, None, :, None], known

    def encode_history(self, td: TensorDictBase) -> tuple[Tensor, Tensor]:
        """History + context tokens ``[B, Lz + Np (+1), W]`` and their mask (the action-free part of the memory)."""
        x, mask = self.history(td[keys.TOKENS], td[keys.TOKEN_MASK], td[keys.POINTS], td[keys.POINT_VISIBLE])
        z, p = x[:, : self.Lz], x[:, self.Lz :]
        parts = [self.pos_z(z) + self.group[1], self.pos_p(p) + self.group[1]]
        if self.language.enabled:
            parts.append(self.pos_context(self.language(td)[:, None]))
            mask = torch.cat([mask, mask.new_ones(mask.shape[0], 1)], dim=1)
        return torch.cat(parts, dim=1), mask

    def memory(self, hist: Tensor, hist_mask: Tensor, action_chunk: Tensor) -> tuple[Tensor, Tensor]:
        """Conditioning sequence ``[hist | actions] [B, Lm, W]`` (LayerNorm-ed) and mask; world-frame actions."""
        act = self.pos_action(self.action_embed(self.action_normalizer.normalize(action_chunk)))
        mem = torch.cat([hist, act], dim=1)
        mask = torch.cat([hist_mask, hist_mask.new_ones(act.shape[:2])], dim=1)
        return self.memory_norm(mem), mask

    # --- denoiser ------------------------------------------------------------------------------------
    def denoise(
        self, z_tau: Tensor, p_tau: Tensor, tau: Tensor, memory: Tensor, memory_mask: Tensor, token_mask: Tensor,
        relative: tuple[Tensor, Tensor] | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Normalized noisy displacements ``z^tau [B, Lz, D], P^tau [B, Lp, H', 3]`` -> clean ones (same shapes);
        ``relative``: the per-token action embeddings (``relative_embeddings``)."""
        c = self.time(tau)
        z = self.pos_z(self.z_in(z_tau)) + self.group[0]
        p = self.pos_p(self.p_in(patchify_points(p_tau, self.g))) + self.group[0]
        if relative is not None:
            z, p = z + relative[0], p + relative[1]
        x = torch.cat([z, p], dim=1)
        x_mask = torch.cat([token_mask.to(torch.bool), token_mask.new_ones(p.shape[:2], dtype=torch.bool)], dim=1)
        for blk in self.blocks:
            x = blk(x, memory=memory, memory_mask=memory_mask, x_mask=x_mask, cond=c)
        z_hat = self.final_z(x[:, : self.Lz], c)
        p_hat = unpatchify_points(self.final_p(x[:, self.Lz :], c), self.g, self.Hp)
        return z_hat, p_hat

    # --- training ------------------------------------------------------------------------------------
    def loss(self, td: TensorDictBase) -> dict[str, Tensor]:
        """``L_f = ||o_hat^tau - o||^2`` (Eq. humanpretrain); points and visual terms, visual x ``visual_weight``.

        Returns ``loss_points``, ``loss_visual`` (weighted), ``loss_dynamics`` (their sum), and the unweighted
        ``mse_points``, ``mse_visual``; all in normalized displacement space. Padded tokens are excluded.
        """
        dz, dp = self.displacement(td, td[keys.FUTURE_TOKENS], td[keys.FUTURE_POINTS])
        x_z, x_p = self.dz_normalizer.normalize(dz), self.dp_normalizer.normalize(dp)
        B = x_z.shape[0]
        tau = flow.sample_tau(B, device=x_z.device, dist=self.cfg.tau_dist, dtype=x_z.dtype)
        if self.cfg.tau_zero_prob > 0:  # DGAC's one-step regime: predict from pure noise
            tau = torch.where(torch.rand(B, device=tau.device) < self.cfg.tau_zero_prob, torch.zeros_like(tau), tau)
        eps_z, eps_p = torch.randn_like(x_z), torch.randn_like(x_p)
        hist, hist_mask = self.encode_history(td)
        chunk = td[keys.ACTION_CHUNK]
        memory, mem_mask = self.memory(hist, hist_mask, chunk)
        # points: frames of the future trajectory up to t are observed: given clean, not in the loss
        amask = td.get(keys.ACTION_MASK, None)
        horizon = (amask.sum(1) - 1).clamp_min(0) if amask is not None else torch.full(
            (B,), chunk.shape[1] - 1, device=chunk.device)
        observed, known = self.known_future(td, horizon)
        p_tau = torch.where(observed, known, flow.interpolate(x_p, eps_p, tau))
        z_hat, p_hat = self.denoise(flow.interpolate(x_z, eps_z, tau), p_tau, tau,
                                    memory, mem_mask, td[keys.TOKEN_MASK], self.relative_embeddings(td, chunk))
        mse_visual = masked_mse(z_hat, x_z, td[keys.TOKEN_MASK]).mean()
        future = (~observed).to(p_hat.dtype)  # [B, 1, H', 1]
        mse_points = ((p_hat - x_p).square() * future).sum() / (future.sum() * self.Lp * 3).clamp_min(1.0)
        loss_visual = self.cfg.visual_weight * mse_visual
        return {"loss_points": mse_points, "loss_visual": loss_visual, "loss_dynamics": mse_points + loss_visual,
                "mse_points": mse_points.detach(), "mse_visual": mse_visual.detach()}

    # --- prediction (DGAC) ---------------------------------------------------------------------------
    @torch.no_grad()
    def predict(
        self,
        td: TensorDictBase,
        action_chunks: Tensor,
        steps: int | None = None,
        noise: tuple[Tensor, Tensor] | None = None,
        generator: torch.Generator | None = None,
    ) -> tuple[Tensor, Tensor]:
        """Future states of ``N`` candidate chunks per history (Alg. 1, ``o_hat^(n) = f(o_{t-H'+1:t}, a^(n))``).

        ``td`` ``[B]`` (tokens, token_mask, points, point_visible, language), ``action_chunks [B, N, H, 20]``
        (world frame), optional ``noise = (eps_z [B, N, Lz, D], eps_P [B, N, Lp, H', 3])`` ->
        ``z_hat [B, N, Lz, D]``, ``P_hat [B, N, Lp, H', 3]`` (absolute; padded tokens copy ``z_t``). The
        history is encoded once and shared by the ``N`` candidates.
        """
        B, N = action_chunks.shape[:2]
        hist, hist_mask = self.encode_history(td)
        rep = lambda x: x.repeat_interleave(N, dim=0)
        chunks = action_chunks.flatten(0, 1)
        memory, mem_mask = self.memory(rep(hist), rep(hist_mask), chunks)
        token_mask = rep(td[keys.TOKEN_MASK])
        relative = self.relative_embeddings(td, chunks, repeat=N)
        nz, np_ = self.Lz * self.D, self.Lp * self.Hp * 3
        if noise is None:
            eps = torch.randn(B * N, nz + np_, generator=generator, device=hist.device, dtype=hist.dtype)
        else:
            eps_z, eps_p = noise
            if tuple(eps_z.shape) != (B, N, self.Lz, self.D) or tuple(eps_p.shape) != (B, N, self.Lp, self.Hp, 3):
                raise ValueError(f"noise must be ([{B}, {N}, {self.Lz}, {self.D}], "
                                 f"[{B}, {N}, {self.Lp}, {self.Hp}, 3]), "
                                 f"got ({tuple(eps_z.shape)}, {tuple(eps_p.shape)})")
            eps = torch.cat([eps_z.reshape(B * N, nz), eps_p.reshape(B * N, np_)], dim=1)

        observed, known = self.known_future(td, torch.full((B,), action_chunks.shape[2] - 1, device=hist.device))
        observed, known = rep(observed), rep(known)

        def velocity(x: Tensor, tau: Tensor) -> Tensor:
            z_tau = x[:, :nz].reshape(-1, self.Lz, self.D)
            p_tau = torch.where(observed, known, x[:, nz:].reshape(-1, self.Lp, self.Hp, 3))
            z_hat, p_hat = self.denoise(z_tau, p_tau, tau, memory, mem_mask, token_mask, relative)
            p_hat = torch.where(observed, known, p_hat)
            x_hat = torch.cat([z_hat.flatten(1), p_hat.flatten(1)], dim=1)
            return flow.velocity_from_x(x_hat, x, tau)

        x = flow.euler_integrate(velocity, eps, steps=steps or self.cfg.flow_steps)
        dz = self.dz_normalizer.unnormalize(x[:, :nz].reshape(B, N, self.Lz, self.D))
        dp = self.dp_normalizer.unnormalize(x[:, nz:].reshape(B, N, self.Lp, self.Hp, 3))
        mask = td[keys.TOKEN_MASK][:, None, :, None].to(torch.bool)
        z_hat = td[keys.TOKENS][:, None] + torch.where(mask, dz, torch.zeros_like(dz))
        p_hat = td[keys.POINTS][:, None, :, -1:, :] + dp
        # frames of the future trajectory up to t are observed: copy them from the history
        n_obs = max(0, self.Hp - (action_chunks.shape[2] - 1))
        if n_obs:
            p_hat = torch.cat([td[keys.POINTS][:, None, :, self.Hp - n_obs :, :].expand(-1, N, -1, -1, -1),
                               p_hat[..., n_obs:, :]], dim=-2)
        return z_hat, p_hat
