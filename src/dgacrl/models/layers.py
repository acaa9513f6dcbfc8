"""Shared network blocks of the policy, dynamics and value models (paper Appendix "Network Architecture").

One implementation of each block, used by every model:

- ``sinusoidal_embedding`` / ``TimestepEmbedder``: flow time ``tau`` in [0, 1] -> ``[B, W]`` (DiT style).
- ``MLP``: Linear -> GELU -> Linear.
- ``Attention``: multi-head (self or cross) attention on ``F.scaled_dot_product_attention`` with key
  padding masks and an optional causal mask.
- ``TransformerBlock``: pre-norm ``[self-attn] -> [cross-attn] -> MLP``; optionally modulated by a global
  conditioning vector through adaLN-Zero (DiT, Peebles & Xie 2023: shift/scale/gate per sub-layer,
  zero-initialized so each block starts as the identity).
- ``AdaLNFinal``: the DiT output layer (adaLN shift/scale, then a linear head initialized to zero).
- ``LearnedPositions``: learnable absolute positional embeddings of a fixed-length token sequence.
- ``Normalizer``: per-dimension mean/std buffers, fitted by the caller, saved in the ``state_dict``.
"""

from __future__ import annotations

import math
import warnings

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = [
    "AdaLNFinal",
    "Attention",
    "LearnedPositions",
    "MLP",
    "Normalizer",
    "TimestepEmbedder",
    "TransformerBlock",
    "count_parameters",
    "init_linear",
    "sinusoidal_embedding",
]


def count_parameters(module: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of ``module``."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


def init_linear(module: nn.Module) -> None:
    """Xavier-uniform weights and zero biases for every ``nn.Linear`` in ``module`` (DiT initialization)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


# ---------------------------------------------------------------------------------------------------
# Normalization of data (not activations)
# ---------------------------------------------------------------------------------------------------


class Normalizer(nn.Module):
    """Per-dimension affine normalization ``(x - mean) / std`` with statistics stored as buffers.

    ``shape`` is the event shape (e.g. ``20`` for actions, ``(H', 3)`` for point displacements); inputs are
    ``[..., *shape]``. Until ``fit`` is called it is the identity (mean 0, std 1) and ``fitted`` is False.
    ``std`` is clamped below at ``min_std`` so constant dimensions (one-hot categories, a resting object's
    height) map to 0 instead of dividing by zero. The buffers (``mean``, ``std``, ``fitted``) are part of
    the ``state_dict``, so a checkpoint restores the normalization with the weights.
    """

    def __init__(self, shape: int | tuple[int, ...], min_std: float = 1e-3):
        super().__init__()
        self.shape = (shape,) if isinstance(shape, int) else tuple(shape)
        if min_std <= 0:
            raise ValueError(f"min_std must be > 0, got {min_std=}")
        self.min_std = float(min_std)
        self.register_buffer("mean", torch.zeros(self.shape))
        self.register_buffer("std", torch.ones(self.shape))
        self.register_buffer("fitted", torch.tensor(False))
        self._warned = False

    def extra_repr(self) -> str:
        return f"shape={self.shape}, min_std={self.min_std}, fitted={bool(self.fitted)}"

    def _check(self, x: Tensor) -> None:
        n = len(self.shape)
        if tuple(x.shape[x.ndim - n :]) != self.shape:
            raise ValueError(f"Normalizer expects [..., {', '.join(map(str, self.shape))}], got {tuple(x.shape)}")

    @torch.no_grad()
    def fit(self, x: Tensor, mask: Tensor | None = None) -> Normalizer:
        """Fit mean/std over all leading dims of ``x [..., *shape]``; ``mask [...]`` (bool) selects samples."""
        self._check(x)
        flat = x.reshape(-1, *self.shape).to(torch.float64)
        if mask is not None:
            if tuple(mask.shape) != tuple(x.shape[: x.ndim - len(self.shape)]):
                raise ValueError(f"mask must have shape {tuple(x.shape[: x.ndim - len(self.shape)])}, "
                                 f"got {tuple(mask.shape)}")
            flat = flat[mask.reshape(-1).to(torch.bool)]
        if flat.shape[0] < 2:
            raise ValueError(f"Normalizer.fit needs at least 2 samples, got {flat.shape[0]}")
        if not torch.isfinite(flat).all():
            raise ValueError("Normalizer.fit got non-finite values")
        self.mean.copy_(flat.mean(0).to(self.mean.dtype))
        self.std.copy_(flat.std(0).clamp_min(self.min_std).to(self.std.dtype))
        self.fitted.fill_(True)
        return self

    def _warn_unfitted(self) -> None:
        if not bool(self.fitted) and not self._warned:
            self._warned = True
            warnings.warn(f"{self.__class__.__name__}{self.shape} is used before fit(); it is the identity. "
                          "Call the model's fit_normalizers(batch) on a representative batch first.",
                          stacklevel=3)

    def normalize(self, x: Tensor) -> Tensor:
        """``[..., *shape] -> [..., *shape]``: ``(x - mean) / std``."""
        self._warn_unfitted()
        return (x - self.mean) / self.std

    def unnormalize(self, x: Tensor) -> Tensor:
        """``[..., *shape] -> [..., *shape]``: ``x * std + mean``."""
        self._warn_unfitted()
        return x * self.std + self.mean

    def forward(self, x: Tensor) -> Tensor:
        return self.normalize(x)


# ---------------------------------------------------------------------------------------------------
# Embeddings
# ---------------------------------------------------------------------------------------------------


def sinusoidal_embedding(tau: Tensor, dim: int, scale: float = 1000.0, max_period: float = 10000.0) -> Tensor:
    """``tau [B] -> [B, dim]``: ``[cos(s tau f_k), sin(s tau f_k)]``, ``f_k = max_period^(-k / (dim/2))``.

    ``scale`` maps flow time in [0, 1] to the DiT/DDPM timestep range so the high frequencies resolve it.
    """
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=tau.device) / half)
    args = scale * tau.float()[:, None] * freqs[None]
    emb = torch.cat([torch.cos(args), torch.sin(args)], dim=-1)
    if dim % 2:
        emb = torch.cat([emb, torch.zeros_like(emb[:, :1])], dim=-1)
    return emb.to(tau.dtype if tau.is_floating_point() else torch.float32)


class TimestepEmbedder(nn.Module):
    """Flow time ``tau [B] -> [B, W]``: sinusoidal features then ``Linear -> SiLU -> Linear`` (DiT)."""

    def __init__(self, width: int, freq_dim: int | None = None):
        super().__init__()
        self.freq_dim = freq_dim or width
        self.mlp = nn.Sequential(nn.Linear(self.freq_dim, width), nn.SiLU(), nn.Linear(width, width))

    def forward(self, tau: Tensor) -> Tensor:
        return self.mlp(sinusoidal_embedding(tau, self.freq_dim).to(self.mlp[0].weight.dtype))


class MLP(nn.Module):
    """``[..., in] -> [..., out]``: ``Linear -> GELU(tanh) -> Dropout -> Linear``."""

    def __init__(self, in_dim: int, hidden: int, out_dim: int | None = None, dropout: float = 0.0):
        super().__init__()
        self.fc1 = nn.Linear(in_dim, hidden)
        self.fc2 = nn.Linear(hidden, out_dim or in_dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: Tensor) -> Tensor:
        return self.fc2(self.drop(F.gelu(self.fc1(x), approximate="tanh")))


class LearnedPositions(nn.Module):
    """Learnable absolute positional embeddings ``[n, W]`` added to ``x [B, L, W]`` (``L <= n``)."""

    def __init__(self, n: int, width: int, std: float = 0.02):
        super().__init__()
        self.weight = nn.Parameter(torch.randn(n, width) * std)

    def forward(self, x: Tensor) -> Tensor:
        if x.shape[-2] > self.weight.shape[0]:
            n = self.weight.shape[0]
            raise ValueError(f"sequence of {x.shape[-2]} tokens exceeds the {n} learned positions")
        return x + self.weight[: x.shape[-2]]


# ---------------------------------------------------------------------------------------------------
# Attention and transformer blocks
# ---------------------------------------------------------------------------------------------------


def attention_mask(
    batch: int, lq: int, lk: int, key_mask: Tensor | None, causal: bool, device: torch.device
) -> Tensor | None:
    """Boolean SDPA mask ``[B, 1, Lq, Lk]`` (True = may attend) from a key padding mask and/or causality."""
    if key_mask is None and not causal:
        return None
    mask = torch.ones(batch, 1, lq, lk, dtype=torch.bool, device=device)
    if key_mask is not None:
        mask = mask & key_mask[:, None, None, :].to(torch.bool)
    if causal:
        mask = mask & torch.ones(lq, lk, dtype=torch.bool, device=device).tril()
    return mask


class Attention(nn.Module):
    """Multi-head attention ``x [B, Lq, W], memory [B, Lk, W] -> [B, Lq, W]`` (self-attention if no memory).

    ``key_mask [B, Lk]`` is True for real keys; ``causal`` lets query ``i`` see keys ``j <= i`` only.
    """

    def __init__(self, width: int, heads: int, dropout: float = 0.0):
        super().__init__()
        if width % heads:
            raise ValueError(f"width={width} is not divisible by heads={heads}")
        self.heads = heads
        self.dropout = dropout
        self.q = nn.Linear(width, width)
        self.kv = nn.Linear(width, 2 * width)
        self.out = nn.Linear(width, width)

    def forward(
        self, x: Tensor, memory: Tensor | None = None, key_mask: Tensor | None = None, causal: bool = False
    ) -> Tensor:
        mem = x if memory is None else memory
        B, Lq, W = x.shape
        Lk = mem.shape[1]
        q = self.q(x).view(B, Lq, self.heads, W // self.heads).transpose(1, 2)
        k, v = self.kv(mem).view(B, Lk, 2, self.heads, W // self.heads).permute(2, 0, 3, 1, 4)
        if key_mask is None and causal and Lq == Lk:
            mask, is_causal = None, True
        else:
            mask, is_causal = attention_mask(B, Lq, Lk, key_mask, causal, x.device), False
        y = F.scaled_dot_product_attention(
            q, k, v, attn_mask=mask, dropout_p=self.dropout if self.training else 0.0, is_causal=is_causal
        )
        return self.out(y.transpose(1, 2).reshape(B, Lq, W))


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    """adaLN: ``x [B, L, W] * (1 + scale [B, W]) + shift [B, W]``."""
    return x * (1 + scale[:, None]) + shift[:, None]


class TransformerBlock(nn.Module):
    """Pre-norm transformer block ``x [B, L, W] -> [B, L, W]``.

    ``x = x + g_sa * SelfAttn(LN(x))`` (if ``self_attn``), ``x = x + g_ca * CrossAttn(LN(x), memory)``
    (if ``cross_attn``), ``x = x + g_mlp * MLP(LN(x))``. With ``adaln`` the LayerNorms have no affine
    parameters; a global vector ``cond [B, W]`` gives per-sub-layer ``(shift, scale, gate)`` through
    ``Linear(SiLU(cond))`` initialized to zero (adaLN-Zero), so the block starts as the identity. Without
    ``adaln`` the gates are 1 and the LayerNorms are affine.
    """

    def __init__(
        self,
        width: int,
        heads: int,
        mlp_ratio: float = 4.0,
        dropout: float = 0.0,
        self_attn: bool = True,
        cross_attn: bool = False,
        adaln: bool = False,
        causal: bool = False,
    ):
        super().__init__()
        if not (self_attn or cross_attn):
            raise ValueError("a TransformerBlock needs self_attn or cross_attn")
        self.causal = causal
        self.adaln = adaln
        affine = not adaln
        self.subs = [s for s, on in (("sa", self_attn), ("ca", cross_attn), ("mlp", True)) if on]
        self.norms = nn.ModuleDict({s: nn.LayerNorm(width, elementwise_affine=affine, eps=1e-6) for s in self.subs})
        self.sa = Attention(width, heads, dropout) if self_attn else None
        self.ca = Attention(width, heads, dropout) if cross_attn else None
        self.mlp = MLP(width, int(width * mlp_ratio), width, dropout)
        self.drop = nn.Dropout(dropout)
        if adaln:
            self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 3 * len(self.subs) * width))
            nn.init.zeros_(self.ada[1].weight)
            nn.init.zeros_(self.ada[1].bias)

    def zero_init(self) -> None:
        """Re-apply the adaLN-Zero initialization (after a model-wide re-initialization)."""
        if self.adaln:
            nn.init.zeros_(self.ada[1].weight)
            nn.init.zeros_(self.ada[1].bias)

    def forward(
        self,
        x: Tensor,
        memory: Tensor | None = None,
        memory_mask: Tensor | None = None,
        x_mask: Tensor | None = None,
        cond: Tensor | None = None,
    ) -> Tensor:
        if self.adaln:
            if cond is None:
                raise ValueError("this block uses adaLN and needs cond [B, W]")
            mods = self.ada(cond).chunk(3 * len(self.subs), dim=-1)
        for i, s in enumerate(self.subs):
            h = self.norms[s](x)
            if self.adaln:
                shift, scale, gate = mods[3 * i : 3 * i + 3]
                h = modulate(h, shift, scale)
            if s == "sa":
                h = self.sa(h, key_mask=x_mask, causal=self.causal)
            elif s == "ca":
                if memory is None:
                    raise ValueError("this block cross-attends and needs memory [B, Lk, W]")
                h = self.ca(h, memory, key_mask=memory_mask)
            else:
                h = self.mlp(h)
            h = self.drop(h)
            x = x + (gate[:, None] * h if self.adaln else h)
        return x


class AdaLNFinal(nn.Module):
    """DiT output layer ``x [B, L, W], cond [B, W] -> [B, L, out]``: adaLN (shift, scale), zero-init linear."""

    def __init__(self, width: int, out_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False, eps=1e-6)
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 2 * width))
        self.linear = nn.Linear(width, out_dim)
        self.zero_init()

    def zero_init(self) -> None:
        for lin in (self.ada[1], self.linear):
            nn.init.zeros_(lin.weight)
            nn.init.zeros_(lin.bias)

    def forward(self, x: Tensor, cond: Tensor) -> Tensor:
        shift, scale = self.ada(cond).chunk(2, dim=-1)
        return self.linear(modulate(self.norm(x), shift, scale))
