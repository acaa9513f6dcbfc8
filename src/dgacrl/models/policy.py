"""Flow-matching policy pi_theta (paper Eq. modeling_action_dynamics_value, Appendix "Network Architecture").

``a_hat_{t:t+H-1} = pi_theta(s_{t-H'+1:t}, z_{t-H'+1:t}; m_t^pi, I_t)``: an encoder-decoder transformer in the
style of Diffusion Policy (Chi et al. 2023), trained with x-prediction flow matching (Eq. humanpretrain).

Conditioning sequence (encoder input, ``Lc = P + P*Lz + [1] + 1`` tokens with ``P = policy_history``)::

    [ s_{t-P+1..t} (P wrist tokens) | z_{t-P+1..t} (P*Lz visual tokens, masked by hist_token_mask)
      | language (if configured) | improvement indicator I in {0, 1, 2=null} ]

each linearly projected (the wrist state is normalized with the action normalizer: same 20-D layout), plus
learned positional embeddings (with ``relative_effector``, not in the paper, each visual token of frame k also
gets ``MLP(s_k's hand positions - the token's position, closures)``: where the gripper is relative to *this*
object is one input instead of a difference of world-frame vectors), then ``enc_layers`` self-attention blocks -> the context ``h_t``
(``keys.CONTEXT`` / ``keys.CONTEXT_MASK``). The context does not depend on the flow time, so DGAC and
classifier-free guidance encode each context once per sample and reuse it at every Euler step.

Decoder: noisy action tokens ``Linear(a^tau) + pos_k + e(tau)``, ``layers`` blocks of causal
self-attention + cross-attention to ``[e(tau) | h_t]`` + MLP, a LayerNorm and a linear head -> ``x_hat``.
The flow-time embedding ``e(tau)`` is a memory token and is added to every action token (deviation from
DP, where it is an encoder token: keeping it out of the encoder keeps ``encode`` tau-free).

Actions are normalized inside (``action_normalizer``, fitted by the caller); ``denoise`` / ``velocity``
work in normalized space, ``sample`` returns world-frame actions.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from dgacrl import keys
from dgacrl.models import flow
from dgacrl.models.config import PolicyConfig
from dgacrl.models.dynamics import RELATIVE_FEATURES, relative_action_features
from dgacrl.models.language import LanguageEmbedding
from dgacrl.models.layers import MLP, LearnedPositions, Normalizer, TimestepEmbedder, TransformerBlock, init_linear

NULL_INDICATOR = 2  # I = null: unconditional (classifier-free guidance dropout)
NUM_INDICATORS = 3  # I in {0, 1, null}


def indicator_tensor(indicator: int | Tensor, batch: int, device: torch.device) -> Tensor:
    """``int`` or ``[B]`` -> ``[B]`` long in {0, 1, 2}; anything else raises."""
    ind = torch.as_tensor(indicator, device=device).long()
    if ind.ndim == 0:
        ind = ind.expand(batch)
    if tuple(ind.shape) != (batch,):
        raise ValueError(f"indicator must be an int or a [{batch}] tensor, got shape {tuple(ind.shape)}")
    if ind.numel() and (int(ind.min()) < 0 or int(ind.max()) >= NUM_INDICATORS):
        raise ValueError(f"indicator values must be 0, 1 or {NULL_INDICATOR} (null), got {ind.unique().tolist()}")
    return ind


def drop_indicator(indicator: Tensor, p: float, generator: torch.Generator | None = None) -> Tensor:
    """``[B] -> [B]``: replace each entry by null (2) with probability ``p`` (CFG dropout, CFGRL)."""
    if p <= 0:
        return indicator
    drop = torch.rand(indicator.shape, generator=generator, device=indicator.device) < p
    return torch.where(drop, torch.full_like(indicator, NULL_INDICATOR), indicator)


class FlowPolicy(nn.Module):
    """x-prediction flow policy: ``encode(td) -> h_t``, ``denoise(a^tau, tau, h_t) -> x_hat [B, H, 20]``."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.cfg = cfg
        s, W, P = cfg.shapes, cfg.width, cfg.policy_history
        self.horizon, self.action_dim = s.chunk, s.action_dim
        self.action_normalizer = Normalizer(s.action_dim)
        self.token_normalizer = Normalizer(s.token_dim)
        self.wrist_in = nn.Linear(s.action_dim, W)
        self.token_in = nn.Linear(s.token_dim, W)
        if cfg.relative_effector:
            self.rel_normalizer = Normalizer(RELATIVE_FEATURES)
            self.rel_embed = MLP(RELATIVE_FEATURES, W, W)
        self.language = LanguageEmbedding(W, s.vocab_size, s.lang_dim)
        self.indicator = nn.Embedding(NUM_INDICATORS, W)
        self.indicator_time = nn.Embedding(NUM_INDICATORS, W) if cfg.indicator_in_time else None
        self.n_context = P + P * s.max_tokens + int(self.language.enabled) + 1
        self.context_pos = LearnedPositions(self.n_context, W)
        block = dict(width=W, heads=cfg.heads, mlp_ratio=cfg.mlp_ratio, dropout=cfg.dropout)
        self.encoder = nn.ModuleList([TransformerBlock(**block) for _ in range(cfg.enc_layers)])
        self.encoder_norm = nn.LayerNorm(W)
        self.time = TimestepEmbedder(W)
        self.action_in = nn.Linear(s.action_dim, W)
        self.action_pos = LearnedPositions(s.chunk, W)
        self.decoder = nn.ModuleList(
            [TransformerBlock(**block, cross_attn=True, causal=True) for _ in range(cfg.layers)]
        )
        self.decoder_norm = nn.LayerNorm(W)
        self.head = nn.Linear(W, s.action_dim)
        init_linear(self)
        nn.init.normal_(self.indicator.weight, std=0.02)
        if self.indicator_time is not None:
            nn.init.zeros_(self.indicator_time.weight)
        nn.init.zeros_(self.head.weight)  # x_hat = 0 (the mean action) at initialization
        nn.init.zeros_(self.head.bias)
        if cfg.relative_effector:  # enabling it on a pretrained policy starts from the same function
            nn.init.zeros_(self.rel_embed.fc2.weight)
            nn.init.zeros_(self.rel_embed.fc2.bias)

    # --- normalization ---------------------------------------------------------------------------------
    @torch.no_grad()
    def fit_normalizers(self, td: TensorDictBase) -> None:
        """Fit action (and wrist) and visual-token statistics on a batch of training windows."""
        self.action_normalizer.fit(td[keys.ACTION_CHUNK], td.get(keys.ACTION_MASK, None))
        self.token_normalizer.fit(td[keys.HIST_TOKENS], td[keys.HIST_TOKEN_MASK])
        self.fit_relative(td)

    @torch.no_grad()
    def fit_relative(self, td: TensorDictBase) -> None:
        """Fit only the ``relative_effector`` features' statistics (e.g. after enabling it on a pretrained policy)."""
        if self.cfg.relative_effector:
            wrist, tokens, tmask = self._history(td)
            self.rel_normalizer.fit(self.relative_features(tokens, wrist), tmask)

    @staticmethod
    def relative_features(tokens: Tensor, wrist: Tensor) -> Tensor:
        """``z [B, P, Lz, D], s [B, P, 20] -> [B, P, Lz, 8]``: each hand's position relative to every token's
        object (the token's position, ``z[..., :3]``) and its closure, per frame."""
        B, P, Lz = tokens.shape[:3]
        rel = relative_action_features(wrist.reshape(B * P, 1, -1), tokens[..., :3].reshape(B * P, Lz, 3))
        return rel.reshape(B, P, Lz, RELATIVE_FEATURES)

    # --- context h_t ---------------------------------------------------------------------------------
    def _history(self, td: TensorDictBase) -> tuple[Tensor, Tensor, Tensor]:
        P = self.cfg.policy_history
        if keys.HIST_WRIST in td.keys():
            return td[keys.HIST_WRIST][:, -P:], td[keys.HIST_TOKENS][:, -P:], td[keys.HIST_TOKEN_MASK][:, -P:]
        if P == 1:  # a rollout observation: the current frame only
            return td[keys.WRIST][:, None], td[keys.TOKENS][:, None], td[keys.TOKEN_MASK][:, None]
        raise KeyError(f"policy_history={P} needs {keys.HIST_WRIST!r}, {keys.HIST_TOKENS!r}, "
                       f"{keys.HIST_TOKEN_MASK!r}")

    def encode(self, td: TensorDictBase, indicator: int | Tensor | None = None) -> TensorDict:
        """Context ``h_t``: TensorDict ``[B]`` with ``context [B, Lc, W]`` and ``context_mask [B, Lc]``.

        Reads ``hist_wrist``, ``hist_tokens``, ``hist_token_mask`` (last ``policy_history`` frames; with
        ``policy_history = 1`` a plain observation with ``wrist_state``/``tokens``/``token_mask`` works too),
        the language keys and ``indicator`` (``[B]``; absent -> null). ``indicator`` overrides the batch.
        """
        wrist, tokens, tmask = self._history(td)
        B = wrist.shape[0]
        if indicator is None:
            indicator = td.get(keys.INDICATOR, None)
        ind = indicator_tensor(NULL_INDICATOR if indicator is None else indicator, B, wrist.device)
        z = self.token_in(self.token_normalizer.normalize(tokens))  # [B, P, Lz, W]
        if self.cfg.relative_effector:
            z = z + self.rel_embed(self.rel_normalizer.normalize(self.relative_features(tokens, wrist)))
        parts = [self.wrist_in(self.action_normalizer.normalize(wrist)), z.flatten(1, 2)]
        masks = [wrist.new_ones(wrist.shape[:2], dtype=torch.bool), tmask.flatten(1, 2).to(torch.bool)]
        if self.language.enabled:
            parts.append(self.language(td)[:, None])
        parts.append(self.indicator(ind)[:, None])
        masks.append(wrist.new_ones(B, len(parts) - 2, dtype=torch.bool))
        x, mask = self.context_pos(torch.cat(parts, dim=1)), torch.cat(masks, dim=1)
        for blk in self.encoder:
            x = blk(x, x_mask=mask)
        out = {keys.CONTEXT: self.encoder_norm(x), keys.CONTEXT_MASK: mask}
        if self.indicator_time is not None:
            out[keys.CONTEXT_COND] = self.indicator_time(ind)
        return TensorDict(out, batch_size=[B])

    @staticmethod
    def expand_context(ctx: TensorDictBase, n: int) -> TensorDictBase:
        """``[B] -> [B * n]``: each context repeated ``n`` times, row ``b * n + i`` is candidate ``i`` of ``b``."""
        idx = torch.arange(ctx.batch_size[0], device=ctx.device).repeat_interleave(n)
        return ctx[idx]

    # --- denoiser and velocity -----------------------------------------------------------------------
    def denoise(self, a_tau: Tensor, tau: Tensor, ctx: TensorDictBase) -> Tensor:
        """``a^tau [B, H, 20] (normalized), tau [B], h_t -> x_hat [B, H, 20]`` (normalized clean chunk)."""
        e_tau = self.time(tau)  # [B, W]
        if keys.CONTEXT_COND in ctx.keys():
            e_tau = e_tau + ctx[keys.CONTEXT_COND]
        memory = torch.cat([e_tau[:, None], ctx[keys.CONTEXT]], dim=1)
        mem_mask = torch.cat([ctx[keys.CONTEXT_MASK].new_ones(a_tau.shape[0], 1), ctx[keys.CONTEXT_MASK]], dim=1)
        x = self.action_pos(self.action_in(a_tau)) + e_tau[:, None]
        for blk in self.decoder:
            x = blk(x, memory=memory, memory_mask=mem_mask)
        return self.head(self.decoder_norm(x))

    def velocity(self, a_tau: Tensor, tau: Tensor, ctx: TensorDictBase) -> Tensor:
        """``v_theta(a^tau, tau; h_t) = (x_hat - a^tau) / (1 - tau)`` (flow.velocity_from_x), normalized space."""
        return flow.velocity_from_x(self.denoise(a_tau, tau, ctx), a_tau, tau)

    # --- sampling ------------------------------------------------------------------------------------
    @torch.no_grad()
    def sample(
        self,
        ctx: TensorDictBase,
        noise: Tensor | None = None,
        steps: int | None = None,
        guidance: float | Tensor = 1.0,
        ctx_uncond: TensorDictBase | None = None,
        velocity_fn: Callable[[Tensor, Tensor], Tensor] | None = None,
        generator: torch.Generator | None = None,
    ) -> Tensor:
        """Integrate from noise ``[B, H, 20]`` to an action chunk ``[B, H, 20]`` (world frame, unnormalized).

        With ``ctx_uncond`` the velocity is classifier-free guided, ``v_u + g (v_c - v_u)``
        (flow.cfg_velocity; both contexts share one batched forward). ``velocity_fn(a^tau, tau) -> v`` (all
        normalized) replaces the policy's field, e.g. DGAC's composition (Eq. comp_fm).
        """
        B = ctx.batch_size[0]
        device = ctx[keys.CONTEXT].device
        if noise is None:
            noise = torch.randn(B, self.horizon, self.action_dim, generator=generator, device=device)
        if tuple(noise.shape) != (B, self.horizon, self.action_dim):
            raise ValueError(f"noise must be [{B}, {self.horizon}, {self.action_dim}], got {tuple(noise.shape)}")
        if velocity_fn is None and ctx_uncond is None:
            velocity_fn = lambda a, tau: self.velocity(a, tau, ctx)
        elif velocity_fn is None:
            both = torch.cat([ctx, ctx_uncond], dim=0)

            def velocity_fn(a: Tensor, tau: Tensor) -> Tensor:
                v_cond, v_uncond = self.velocity(torch.cat([a, a]), torch.cat([tau, tau]), both).chunk(2)
                return flow.cfg_velocity(v_cond, v_uncond, guidance)

        a = flow.euler_integrate(velocity_fn, noise, steps=steps or self.cfg.flow_steps)
        return self.action_normalizer.unnormalize(a)

    # --- training ------------------------------------------------------------------------------------
    def loss(self, td: TensorDictBase, weight: Tensor | None = None) -> dict[str, Tensor]:
        """x-prediction flow-matching loss ``L_pi = ||a_hat^tau - a||^2`` (Eq. humanpretrain).

        ``sample_loss`` times the optional per-sample ``weight [B]`` (AWR), averaged over the batch ->
        ``{"loss_policy": []}``.
        """
        per = self.sample_loss(td)
        if weight is not None:
            per = per * weight
        return {"loss_policy": per.mean()}

    def sample_loss(self, td: TensorDictBase, indicator: int | Tensor | None = None, eps: Tensor | None = None,
                    tau: Tensor | None = None) -> Tensor:
        """``L_pi`` per sample ``[B]``: the mean squared error over the valid steps of ``action_mask``
        (normalized actions), conditioned on ``indicator`` (None: the batch's), at the given noise ``eps
        [B, H, 20]`` and flow times ``tau [B]`` (None: drawn, ``tau`` from ``cfg.tau_dist``)."""
        a = self.action_normalizer.normalize(td[keys.ACTION_CHUNK])  # [B, H, 20]
        B, H = a.shape[:2]
        mask = td.get(keys.ACTION_MASK, None)
        mask = a.new_ones(B, H, dtype=torch.bool) if mask is None else mask.to(torch.bool)
        ctx = self.encode(td, indicator=indicator)
        eps = torch.randn_like(a) if eps is None else eps
        tau = flow.sample_tau(B, device=a.device, dist=self.cfg.tau_dist, dtype=a.dtype) if tau is None else tau
        x_hat = self.denoise(flow.interpolate(a, eps, tau), tau, ctx)
        x_hat = torch.where(mask[..., None], x_hat, a)  # padded steps contribute 0, the mean is renormalized:
        return flow.flow_matching_loss(x_hat, a, reduction="none") * (H / mask.sum(1).clamp_min(1))
