"""Value model V_psi (paper Eq. modeling_action_dynamics_value; Appendix "Network Architecture").

``V_hat_t = V_psi(o_t; m_t^V)`` with ``m_t^V`` = language and the current wrist state ``s_t``. State tokens
``[ z_t (Lz) | P_t patchified (Lp/g) | s_t (1) | language (0/1) ]`` get learned positional embeddings and
``enc_layers`` self-attention blocks; then a learnable *value token* is the decoder query that
cross-attends to them through ``layers`` blocks (cross-attention + MLP); its output feature goes through a
LayerNorm and a linear head to the scalar ``V_hat_t``.

With ``relative_effector`` (not in the paper; docs/deviations.md) each state token also receives, MLP-embedded,
the wrist state's hand positions minus that token's object position at t (object tokens: the token's
position; point tokens: the group's centroid) and the closures (``dynamics.relative_action_features`` of the
one-step "chunk" ``s_t``): whether the gripper is at, around or away from *this* object is then one feature
instead of a difference the attention must learn from a few hundred robot episodes.

Loss: ``L_V = ||V_hat_t - V_t||^2`` with ``V_t = gamma^(T-t) r_T`` (``value_target``), plus (when deployed,
paper weight 10) the TD term ``L_TD = ||V_hat_t - (r_t + gamma (1 - done) V_hat_{t+1})||^2`` on ``next``
with the bootstrap target computed without gradient (RISE / Sutton 1988).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from dgacrl import keys
from dgacrl.models.config import ValueConfig
from dgacrl.models.dynamics import RELATIVE_FEATURES, object_anchors, relative_action_features
from dgacrl.models.language import LanguageEmbedding
from dgacrl.models.layers import MLP, LearnedPositions, Normalizer, TransformerBlock, init_linear
from dgacrl.models.state import StateTokenizer

STATE_KEYS = (keys.TOKENS, keys.TOKEN_MASK, keys.POINTS, keys.POINT_VISIBLE, keys.WRIST)


class ValueModel(nn.Module):
    """``forward(td) -> V [B]``; ``predict_from(...)`` scores states with any leading dims (DGAC: ``[B, N]``)."""

    def __init__(self, cfg: ValueConfig):
        super().__init__()
        self.cfg = cfg
        s, W = cfg.shapes, cfg.width
        self.point_frames = s.history if cfg.point_frames is None else cfg.point_frames
        self.state = StateTokenizer(s.token_dim, s.n_points, self.point_frames, cfg.points_per_token, W)
        self.wrist_normalizer = Normalizer(s.action_dim)
        self.wrist_in = nn.Linear(s.action_dim, W)
        if cfg.relative_effector:
            self.rel_normalizer = Normalizer(RELATIVE_FEATURES)
            self.rel_embed = MLP(RELATIVE_FEATURES, W, W)
        self.language = LanguageEmbedding(W, s.vocab_size, s.lang_dim)
        n = s.max_tokens + s.n_points // cfg.points_per_token + 1 + int(self.language.enabled)
        self.pos = LearnedPositions(n, W)
        block = dict(width=W, heads=cfg.heads, mlp_ratio=cfg.mlp_ratio, dropout=cfg.dropout)
        self.encoder = nn.ModuleList([TransformerBlock(**block) for _ in range(cfg.enc_layers)])
        self.encoder_norm = nn.LayerNorm(W)
        self.query = nn.Parameter(torch.randn(1, 1, W) * 0.02)
        self.decoder = nn.ModuleList(
            [TransformerBlock(**block, self_attn=False, cross_attn=True) for _ in range(cfg.layers)]
        )
        self.head = nn.Sequential(nn.LayerNorm(W), nn.Linear(W, 1))
        init_linear(self)
        nn.init.zeros_(self.head[1].weight)  # V = 0 at initialization
        nn.init.zeros_(self.head[1].bias)
        if cfg.relative_effector:  # enabling it on a pretrained V starts from the same function
            nn.init.zeros_(self.rel_embed.fc2.weight)
            nn.init.zeros_(self.rel_embed.fc2.bias)

    @torch.no_grad()
    def fit_normalizers(self, td: TensorDictBase) -> None:
        """Fit the state and wrist input statistics on a batch (reads ``tokens``, ``points``, ``wrist_state``)."""
        self.state.fit(td[keys.TOKENS], td[keys.TOKEN_MASK], td[keys.POINTS])
        self.wrist_normalizer.fit(td[keys.WRIST])
        self.fit_relative(td)

    @torch.no_grad()
    def fit_relative(self, td: TensorDictBase) -> None:
        """Fit only the ``relative_effector`` features' statistics (e.g. after enabling it on a pretrained V)."""
        if self.cfg.relative_effector:
            self.rel_normalizer.fit(self.relative_features(td[keys.TOKENS], td[keys.POINTS], td[keys.WRIST]))

    def relative_features(self, tokens: Tensor, points: Tensor, wrist: Tensor) -> Tensor:
        """``z [B, Lz, D], P [B, Lp, H', 3], s [B, 20] -> [B, Lz + Np, 8]``: each hand's position relative to
        every object token (its position) and point group (centroid at t), and its closure."""
        anchors = torch.cat(object_anchors(tokens, points, self.cfg.points_per_token), dim=1)
        return relative_action_features(wrist[:, None], anchors)

    def predict_from(
        self,
        tokens: Tensor,
        token_mask: Tensor,
        points: Tensor,
        point_visible: Tensor,
        wrist: Tensor,
        instruction_id: Tensor | None = None,
        lang: Tensor | None = None,
    ) -> Tensor:
        """``z [..., Lz, D], mask [..., Lz], P [..., Lp, H', 3], visible [..., Lp, H'], s [..., 20] -> V [...]``.

        Any leading dims (e.g. DGAC's ``[B, N]`` predicted futures ``z_hat, P_hat``); language inputs have the
        same leading dims (``instruction_id [...]``, ``lang [..., D_lang]``).
        """
        lead = wrist.shape[:-1]
        flat = lambda x, k: None if x is None else x.reshape(-1, *x.shape[x.ndim - k :])
        points, point_visible = points[..., -self.point_frames :, :], point_visible[..., -self.point_frames :]
        x, mask = self.state(flat(tokens, 2), flat(token_mask, 1), flat(points, 3), flat(point_visible, 2))
        if self.cfg.relative_effector:
            rel = self.relative_features(flat(tokens, 2), flat(points, 3), flat(wrist, 1))
            x = x + self.rel_embed(self.rel_normalizer.normalize(rel))
        parts = [x, self.wrist_in(self.wrist_normalizer.normalize(flat(wrist, 1)))[:, None]]
        if self.language.enabled:
            iid = None if instruction_id is None else instruction_id.reshape(-1)
            parts.append(self.language.embed(iid, flat(lang, 1))[:, None])
        x = self.pos(torch.cat(parts, dim=1))
        mask = torch.cat([mask, mask.new_ones(mask.shape[0], len(parts) - 1)], dim=1)
        for blk in self.encoder:
            x = blk(x, x_mask=mask)
        memory = self.encoder_norm(x)
        q = self.query.expand(x.shape[0], -1, -1)
        for blk in self.decoder:
            q = blk(q, memory=memory, memory_mask=mask)
        return self.head(q[:, 0]).squeeze(-1).reshape(lead)

    def state_embedding(self, td: TensorDictBase) -> Tensor:
        """Pooled state feature ``[B, W]``: the value token after the decoder and the head's LayerNorm (the
        input of the final linear layer); DGAC's ``"embedding"`` similarity compares states with it."""
        feats = {}
        hook = self.head[0].register_forward_hook(lambda mod, inp, out: feats.setdefault("f", out))
        try:
            self(td)
        finally:
            hook.remove()
        return feats["f"]

    def score_predictions(
        self, td: TensorDictBase, z_hat: Tensor, p_hat: Tensor, wrist: Tensor | None = None
    ) -> Tensor:
        """Alg. 1 ``V_{t+H-1}^(n) = V_psi(o_hat^(n))``: ``z_hat [B, N, Lz, D], P_hat [B, N, Lp, H', 3] -> [B, N]``.

        Token mask and language come from the state ``td`` ``[B]``; predicted points count as visible; the
        wrist is ``wrist [B, N, 20]`` if given (e.g. each candidate's last action ``a_{t+H-1}``), else the
        current ``wrist_state`` of ``td``.
        """
        B, N = z_hat.shape[:2]
        rep = lambda x: None if x is None else x[:, None].expand(B, N, *x.shape[1:])  # noqa: E731
        wrist = rep(td[keys.WRIST]) if wrist is None else wrist
        visible = torch.ones(p_hat.shape[:-1], dtype=torch.bool, device=p_hat.device)
        return self.predict_from(z_hat, rep(td[keys.TOKEN_MASK]), p_hat, visible, wrist,
                                 instruction_id=rep(td.get(keys.INSTRUCTION_ID, None)),
                                 lang=rep(td.get(keys.LANG, None)))

    def forward(self, td: TensorDictBase) -> Tensor:
        """``V_psi(o_t; m_t^V) [B]`` from ``tokens, token_mask, points, point_visible, wrist_state`` + language."""
        return self.predict_from(*(td[k] for k in STATE_KEYS), instruction_id=td.get(keys.INSTRUCTION_ID, None),
                                 lang=td.get(keys.LANG, None))

    def loss(
        self, td: TensorDictBase, td_weight: float | None = None, gamma: float | None = None
    ) -> dict[str, Tensor]:
        """``L_V + td_weight * L_TD`` (Eq. humanpretrain; TD term of Sec. "Optimization Objective").

        Reads ``value_target [B]``; the TD term (only computed when ``td_weight > 0``) reads ``reward [B]``
        (r_t), ``done [B]`` and ``next`` (the state at t+1: tokens, token_mask, points, point_visible,
        wrist_state; language is taken from the root if ``next`` has none). Returns ``loss_mse``,
        ``loss_td`` (weighted), ``loss_value`` (their sum) and, with the TD term, the unweighted ``mse_td``.
        """
        td_weight = self.cfg.td_weight if td_weight is None else td_weight
        gamma = self.cfg.gamma if gamma is None else gamma
        v = self(td)
        loss_mse = (v - td[keys.VALUE_TARGET].to(v.dtype)).square().mean()
        out = {"loss_mse": loss_mse}
        if td_weight > 0:
            mse_td = (v - self.td_target(td, gamma)).square().mean()
            out["loss_td"], out["mse_td"] = td_weight * mse_td, mse_td.detach()
        else:
            out["loss_td"] = torch.zeros((), dtype=v.dtype, device=v.device)
        out["loss_value"] = loss_mse + out["loss_td"]
        return out

    def prediction_loss(self, td: TensorDictBase, dynamics: nn.Module) -> Tensor:
        """``||V(f(o_t, a_{t:t+H-1})) - gamma^(T-t') r_T||^2`` (``prediction_weight``): f's one-step prediction
        (DGAC's default ``dynamics_steps=1``) of the window's end state t' = min(t+H-1, T), without gradient
        into f, scored as DGAC scores it (``dgac.candidates.predicted_wrist``); its target is the window's
        ``value_target`` carried to t' (``value_target * gamma^-(t'-t)``, t' - t from ``action_mask``)."""
        from dgacrl.dgac.candidates import predicted_wrist  # dgac imports the models

        chunk = td[keys.ACTION_CHUNK][:, None]
        with torch.no_grad():
            z_hat, p_hat = dynamics.predict(td, chunk, steps=1)
            z_hat, p_hat = z_hat.float(), p_hat.float()
            wrist = predicted_wrist(td, z_hat, chunk)
        v = self.score_predictions(td, z_hat, p_hat, wrist=wrist)[:, 0]
        ahead = (td[keys.ACTION_MASK].sum(-1) - 1).clamp(min=0).to(v.dtype)
        target = td[keys.VALUE_TARGET].to(v.dtype) * self.cfg.gamma ** (-ahead)
        return (v - target).square().mean()

    @torch.no_grad()
    def td_target(self, td: TensorDictBase, gamma: float) -> Tensor:
        """``r_t + gamma (1 - done) V_psi(o_{t+1})`` ``[B]`` (no gradient through the bootstrap)."""
        nxt = td[keys.NEXT]
        lang = {k: td[k] for k in (keys.INSTRUCTION_ID, keys.LANG) if k in td.keys() and k not in nxt.keys()}
        if lang:
            nxt = nxt.clone(False).update(TensorDict(lang, batch_size=nxt.batch_size))
        v_next = self(nxt)
        done = td[keys.DONE].reshape(v_next.shape).to(v_next.dtype)
        return td[keys.REWARD].reshape(v_next.shape).to(v_next.dtype) + gamma * (1 - done) * v_next
