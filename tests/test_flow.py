"""Tests for dgacrl.models.flow: interpolant, x-prediction velocity, Euler sampling, CFG, composition, loss."""

from __future__ import annotations

import pytest
import torch

from dgacrl.models import flow as f

torch.set_num_threads(1)

DT = torch.float64
MU = torch.tensor([1.0, -2.0], dtype=DT)
SIGMA = torch.tensor([[2.0, 0.8], [0.8, 1.0]], dtype=DT)  # non-diagonal, correlation ~0.57


def _posterior_mean(x_tau: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    """Exact E[x | x_tau], x ~ N(MU, SIGMA), eps ~ N(0, I), x_tau = tau x + (1 - tau) eps: [B, 2], [B] -> [B, 2]."""
    t = tau[:, None, None]
    cov_xt = t**2 * SIGMA + (1 - t) ** 2 * torch.eye(2, dtype=DT)  # Cov(x_tau)
    y = torch.linalg.solve(cov_xt, (x_tau - tau[:, None] * MU)[..., None])[..., 0]
    return MU + tau[:, None] * (y @ SIGMA)  # Cov(x, x_tau) = tau SIGMA (symmetric)


def _exact_velocity(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
    return f.velocity_from_x(_posterior_mean(x, tau), x, tau)


def _whitened_normal(n: int, seed: int) -> torch.Tensor:
    """[n, 2] samples with sample mean exactly 0 and sample covariance exactly I."""
    z = torch.randn(n, 2, generator=torch.Generator().manual_seed(seed), dtype=DT)
    z = z - z.mean(0)
    L = torch.linalg.cholesky(torch.cov(z.T))
    return torch.linalg.solve_triangular(L, z.T, upper=False).T


def test_interpolate_endpoints_and_broadcast() -> None:
    gen = torch.Generator().manual_seed(0)
    x, eps = torch.randn(4, 3, 5, generator=gen), torch.randn(4, 3, 5, generator=gen)
    assert torch.equal(f.interpolate(x, eps, 0.0), eps)
    assert torch.equal(f.interpolate(x, eps, torch.ones(4)), x)
    tau = torch.tensor([0.0, 0.25, 0.5, 1.0])
    xt = f.interpolate(x, eps, tau)
    for i in range(4):
        assert torch.allclose(xt[i], tau[i] * x[i] + (1 - tau[i]) * eps[i])
    assert torch.equal(f.target_velocity(x, eps), x - eps)
    with pytest.raises(ValueError, match="cannot broadcast"):
        f.interpolate(x, eps, torch.ones(3))


def test_velocity_from_true_x() -> None:
    gen = torch.Generator().manual_seed(1)
    x, eps = torch.randn(6, 20, generator=gen, dtype=DT), torch.randn(6, 20, generator=gen, dtype=DT)
    tau = torch.tensor([0.0, 0.1, 0.5, 0.9, 0.99, 0.998], dtype=DT)
    v = f.velocity_from_x(x, f.interpolate(x, eps, tau), tau)
    assert torch.allclose(v, x - eps, atol=1e-9)
    # at tau = 1 the denominator is clamped to 1 - tau_max: finite (0 for the true x), errors scaled by 1000
    one = torch.ones(6, dtype=DT)
    v1 = f.velocity_from_x(x, f.interpolate(x, eps, one), one)
    assert torch.isfinite(v1).all() and v1.abs().max() == 0
    assert torch.allclose(f.velocity_from_x(x + 1e-3, x, one), torch.ones_like(x), atol=1e-9)
    with pytest.raises(ValueError, match="tau_max"):
        f.velocity_from_x(x, x, one, tau_max=1.0)


def test_gaussian_exact_x_prediction_transports_noise_to_target() -> None:
    x0 = torch.randn(20000, 2, generator=torch.Generator().manual_seed(2), dtype=DT)
    x1 = f.euler_integrate(_exact_velocity, x0, steps=200)
    assert x1.shape == x0.shape
    mean, cov = x1.mean(0), torch.cov(x1.T)
    # Tolerances cover Monte-Carlo noise (~1-1.4 % per entry at n = 20000) plus the 200-step Euler
    # bias (covariance ~1.3 % too small); they held for all of seeds 0..99, worst 4.6 % per entry.
    assert (mean - MU).abs().max() < 0.04
    assert ((cov - SIGMA).abs() / SIGMA.abs()).max() < 0.06  # every entry within 6 %
    assert torch.linalg.norm(cov - SIGMA) / torch.linalg.norm(SIGMA) < 0.045


def test_more_euler_steps_reduce_covariance_error() -> None:
    # Whitened noise: the Gaussian flow is affine, so the output's sample statistics are exactly those
    # of the discretized flow -- the remaining error is pure Euler error, with no Monte-Carlo noise.
    x0 = _whitened_normal(2000, seed=3)
    errs = []
    for steps in (5, 20, 50, 200):
        x1 = f.euler_integrate(_exact_velocity, x0, steps=steps)
        assert torch.allclose(x1.mean(0), MU, atol=1e-9)  # the mean path tau*MU is integrated exactly
        errs.append(float(torch.linalg.norm(torch.cov(x1.T) - SIGMA) / torch.linalg.norm(SIGMA)))
    assert errs == sorted(errs, reverse=True) and errs[0] > 0.2 and errs[-1] < 0.02
    assert 5 < errs[1] / errs[3] < 15  # first-order method: 10x the steps ~ 10x smaller error


def test_euler_integrate_schedule_and_validation() -> None:
    seen: list[float] = []

    def const(x: torch.Tensor, tau: torch.Tensor) -> torch.Tensor:
        assert tau.shape == (x.shape[0],) and torch.all(tau == tau[0])
        seen.append(float(tau[0]))
        return torch.full_like(x, 2.0)

    out = f.euler_integrate(const, torch.zeros(3, 4), steps=4, tau0=0.2, tau1=1.0)
    assert torch.allclose(out, torch.full((3, 4), 1.6))  # 2 * (1.0 - 0.2)
    assert seen == pytest.approx([0.2, 0.4, 0.6, 0.8])
    for bad in (0, -1, 2.5):
        with pytest.raises(ValueError, match="steps >= 1"):
            f.euler_integrate(const, torch.zeros(3, 4), steps=bad)  # type: ignore[arg-type]


def test_sample_tau() -> None:
    for dist in ("uniform", "logit_normal"):
        tau = f.sample_tau(50000, generator=torch.Generator().manual_seed(4), dist=dist)
        assert tau.shape == (50000,) and (tau >= 0).all() and (tau < 1).all()
        assert abs(float(tau.mean()) - 0.5) < 0.01  # both are symmetric about 1/2
    u = f.sample_tau(50000, generator=torch.Generator().manual_seed(4))
    ln = f.sample_tau(50000, generator=torch.Generator().manual_seed(4), dist="logit_normal")
    assert abs(float(u.var()) - 1 / 12) < 0.003  # uniform variance
    assert float(ln.var()) < 0.05  # logit-normal concentrates near 1/2 (var ~0.043)
    with pytest.raises(ValueError, match="unknown tau distribution"):
        f.sample_tau(3, dist="gamma")


def test_cfg_velocity() -> None:
    gen = torch.Generator().manual_seed(5)
    vc, vu = torch.randn(4, 8, 3, generator=gen), torch.randn(4, 8, 3, generator=gen)
    assert torch.allclose(f.cfg_velocity(vc, vu, 1.0), vc, atol=1e-6)
    assert torch.equal(f.cfg_velocity(vc, vu, 0.0), vu)
    assert torch.allclose(f.cfg_velocity(vc, vu, 3.0), vu + 3.0 * (vc - vu))
    g = torch.tensor([0.0, 1.0, 2.0, 0.5])
    out = f.cfg_velocity(vc, vu, g)
    for i in range(4):
        assert torch.allclose(out[i], vu[i] + g[i] * (vc[i] - vu[i]))


def test_compose_velocity() -> None:
    gen = torch.Generator().manual_seed(6)
    vcur, vref = torch.randn(5, 7, 20, generator=gen, dtype=DT), torch.randn(5, 7, 20, generator=gen, dtype=DT)
    assert torch.equal(f.compose_velocity(vcur, vref, 0.0), vcur)
    assert torch.allclose(f.compose_velocity(vcur, vref, 1.0), vref)
    w = f.sample_composition_weights(5, generator=gen, dtype=DT)
    out = f.compose_velocity(vcur, vref, w)
    for i in range(5):
        assert torch.allclose(out[i], vcur[i] + w[i] * (vref[i] - vcur[i]))
    # affine in w: f(w) = f(0) + w (f(1) - f(0))
    f0, f1 = f.compose_velocity(vcur, vref, 0.0), f.compose_velocity(vcur, vref, 1.0)
    assert torch.allclose(out, f0 + w[:, None, None] * (f1 - f0))
    a, b = f.compose_velocity(vcur, vref, 0.3), f.compose_velocity(vcur, vref, 0.7)
    assert torch.allclose(f.compose_velocity(vcur, vref, 0.5), (a + b) / 2)


def test_sample_composition_weights() -> None:
    w = f.sample_composition_weights(10000, generator=torch.Generator().manual_seed(7))
    assert w.shape == (10000,) and (w >= 0.1).all() and (w <= 1.0).all()
    assert abs(float(w.mean()) - 0.55) < 0.01 and float(w.min()) < 0.11 and float(w.max()) > 0.99
    w2 = f.sample_composition_weights(100, low=0.4, high=0.5, generator=torch.Generator().manual_seed(7))
    assert (w2 >= 0.4).all() and (w2 <= 0.5).all()
    with pytest.raises(ValueError, match="low <= high"):
        f.sample_composition_weights(3, low=1.0, high=0.1)


def test_flow_matching_loss() -> None:
    x = torch.zeros(3, 4, 5)
    x_hat = torch.stack([torch.full((4, 5), v) for v in (1.0, 2.0, 3.0)])
    per = f.flow_matching_loss(x_hat, x, reduction="none")
    assert per.shape == (3,) and torch.allclose(per, torch.tensor([1.0, 4.0, 9.0]))
    assert torch.allclose(f.flow_matching_loss(x_hat, x), torch.tensor(14.0 / 3))
    w = torch.tensor([1.0, 0.5, 0.0])
    weighted = f.flow_matching_loss(x_hat, x, weight=w, reduction="none")
    assert torch.allclose(weighted, torch.tensor([1.0, 2.0, 0.0]))
    assert torch.allclose(f.flow_matching_loss(x_hat, x, weight=w), torch.tensor(1.0))
    assert torch.allclose(f.flow_matching_loss(x_hat, x, reduction="sum"), torch.tensor(14.0))
    with pytest.raises(ValueError, match="unknown reduction"):
        f.flow_matching_loss(x_hat, x, reduction="max")
    with pytest.raises(ValueError, match="weight must have shape"):
        f.flow_matching_loss(x_hat, x, weight=torch.ones(4))
    with pytest.raises(ValueError, match="same shape"):
        f.flow_matching_loss(x_hat, x[:2])
    # gradient of the mean loss w.r.t. x_hat is 2 (x_hat - x) / numel
    xh = x_hat.clone().requires_grad_(True)
    f.flow_matching_loss(xh, x).backward()
    assert torch.allclose(xh.grad, 2 * x_hat / x_hat.numel())


def test_beta_tau_emphasizes_noisy_times():
    """pi0's Beta(1.5, 1) schedule: tau in [0, 0.999], more mass near tau = 0 (noise) than uniform."""
    tau = f.sample_tau(20000, dist="beta")
    assert float(tau.min()) >= 0.0 and float(tau.max()) <= 0.999
    assert float(tau.mean()) < 0.45 and float((tau < 0.1).float().mean()) > 0.12
