"""Flow-matching math as pure functions (paper Sec. "Preliminaries", x-prediction).

Linear interpolant between noise ``eps ~ N(0, I)`` at ``tau = 0`` and data ``x`` at ``tau = 1``::

    x_tau = tau * x + (1 - tau) * eps,      v = dx_tau / dtau = x - eps.

The network predicts ``x_hat ~ E[x | x_tau]`` (x-prediction); the velocity it implies is
``v = (x_hat - x_tau) / (1 - tau)``. Sampling integrates ``dx/dtau = v(x, tau)`` from noise at
``tau = 0`` to ``tau = 1``. Per-sample scalars (``tau``, guidance, composition weights) are ``[B]``
tensors broadcast over the trailing dims of ``x``.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor

VelocityFn = Callable[[Tensor, Tensor], Tensor]


def _expand_like(t: Tensor | float, x: Tensor) -> Tensor:
    """Scalar or ``[B, ...]`` (a prefix of ``x.shape``) -> broadcastable to ``x`` (trailing singleton dims)."""
    t = torch.as_tensor(t, dtype=x.dtype, device=x.device)
    if t.ndim > x.ndim or tuple(t.shape) != tuple(x.shape[: t.ndim]):
        raise ValueError(f"cannot broadcast shape {tuple(t.shape)} over leading dims of {tuple(x.shape)}")
    return t.reshape(t.shape + (1,) * (x.ndim - t.ndim))


def interpolate(x: Tensor, eps: Tensor, tau: Tensor | float) -> Tensor:
    """``x, eps [B, ...], tau [B] or scalar -> x_tau [B, ...]`` with ``x_tau = tau x + (1 - tau) eps``."""
    t = _expand_like(tau, x)
    return t * x + (1 - t) * eps


def target_velocity(x: Tensor, eps: Tensor) -> Tensor:
    """``[B, ...] -> [B, ...]``: velocity of the linear interpolant, ``v = x - eps``."""
    return x - eps


def velocity_from_x(x_hat: Tensor, x_tau: Tensor, tau: Tensor | float, tau_max: float = 0.999) -> Tensor:
    """``[B, ...] -> [B, ...]``: ``v = (x_hat - x_tau) / (1 - tau)`` from an x-prediction.

    The denominator is clamped below at ``1 - tau_max`` so the velocity stays finite as ``tau -> 1``
    (at ``tau = 1`` the exact ``x_hat - x_tau`` is 0 anyway; the clamp only limits error amplification).
    """
    if not 0.0 <= tau_max < 1.0:
        raise ValueError(f"tau_max must be in [0, 1), got {tau_max}")
    denom = (1 - _expand_like(tau, x_tau)).clamp_min(1.0 - tau_max)
    return (x_hat - x_tau) / denom


def sample_tau(
    batch: int,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dist: str = "uniform",
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """``-> [batch]`` flow times in ``[0, 1)``: ``"uniform"`` U[0, 1), ``"logit_normal"`` sigmoid(N(0, 1)),
    or ``"beta"`` (pi0, Black et al. 2024): ``tau = 0.999 (1 - u)``, ``u ~ Beta(1.5, 1)``, which puts more
    mass on noisy times (tau -> 0 is noise here), where the prediction must come from the conditioning."""
    if dist == "beta":
        u = torch.distributions.Beta(torch.tensor(1.5), torch.tensor(1.0)).sample((batch,)).to(device=device, dtype=dtype)
        return 0.999 * (1.0 - u)
    if dist == "uniform":
        return torch.rand(batch, generator=generator, device=device, dtype=dtype)
    if dist == "logit_normal":
        tau = torch.sigmoid(torch.randn(batch, generator=generator, device=device, dtype=dtype))
        return tau.clamp_max(1.0 - torch.finfo(dtype).eps)  # sigmoid may round to exactly 1
    raise ValueError(f"unknown tau distribution {dist!r}; expected 'uniform', 'logit_normal' or 'beta'")


def euler_integrate(
    velocity_fn: VelocityFn, x0: Tensor, steps: int = 10, tau0: float = 0.0, tau1: float = 1.0
) -> Tensor:
    """``x0 [B, ...] -> x [B, ...]``: ``steps`` uniform Euler steps of ``dx/dtau = velocity_fn(x, tau)``.

    ``velocity_fn(x [B, ...], tau [B]) -> [B, ...]`` is evaluated at ``tau0 + i * dt``, ``i < steps``
    (never at ``tau1`` itself, so the x-prediction velocity is not evaluated at ``tau = 1``).
    """
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 1:
        raise ValueError(f"euler_integrate needs an integer steps >= 1, got {steps!r}")
    dt = (tau1 - tau0) / steps
    x = x0
    for i in range(steps):
        tau = torch.full((x0.shape[0],), tau0 + i * dt, dtype=x0.dtype, device=x0.device)
        x = x + dt * velocity_fn(x, tau)
    return x


def cfg_velocity(v_cond: Tensor, v_uncond: Tensor, guidance: Tensor | float) -> Tensor:
    """``[B, ...] -> [B, ...]``: classifier-free guidance ``v_uncond + g (v_cond - v_uncond)``.

    ``guidance`` is a float or a per-sample ``[B]`` tensor; ``g = 1`` gives ``v_cond``, ``g = 0`` ``v_uncond``.
    """
    return v_uncond + _expand_like(guidance, v_cond) * (v_cond - v_uncond)


def compose_velocity(v_current: Tensor, v_reference: Tensor, w: Tensor | float) -> Tensor:
    """``[B, ...] -> [B, ...]``: DGAC composition (paper Eq. comp_fm) ``v_cur + w (v_ref - v_cur)``.

    ``w`` is a float or a per-sample ``[B]`` tensor; ``w = 0`` gives ``v_current``, ``w = 1`` ``v_reference``.
    """
    return v_current + _expand_like(w, v_current) * (v_reference - v_current)


def sample_composition_weights(
    n: int,
    low: float = 0.1,
    high: float = 1.0,
    generator: torch.Generator | None = None,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> Tensor:
    """``-> [n]`` composition weights ``w_n ~ U(low, high)`` (paper: U(0.1, 1))."""
    if not low <= high:
        raise ValueError(f"need low <= high, got low={low}, high={high}")
    return low + (high - low) * torch.rand(n, generator=generator, device=device, dtype=dtype)


def flow_matching_loss(
    x_hat: Tensor, x: Tensor, reduction: str = "mean", weight: Tensor | None = None
) -> Tensor:
    """x-prediction loss ``||x_hat - x||^2`` (paper Eq. humanpretrain). ``[B, ...] -> []`` or ``[B]``.

    Squared error is averaged over trailing dims per sample, multiplied by the optional per-sample
    ``weight [B]``, then averaged over the batch (``"mean"``), summed (``"sum"``) or returned (``"none"``).
    """
    if x_hat.shape != x.shape:
        raise ValueError(f"x_hat and x must have the same shape, got {tuple(x_hat.shape)} and {tuple(x.shape)}")
    sq = (x_hat - x).square()
    per = sq.reshape(sq.shape[0], -1).mean(-1) if sq.ndim > 1 else sq
    if weight is not None:
        if weight.shape != per.shape:
            raise ValueError(f"weight must have shape {tuple(per.shape)}, got {tuple(weight.shape)}")
        per = per * weight
    if reduction == "none":
        return per
    if reduction == "mean":
        return per.mean()
    if reduction == "sum":
        return per.sum()
    raise ValueError(f"unknown reduction {reduction!r}; expected 'mean', 'sum' or 'none'")
