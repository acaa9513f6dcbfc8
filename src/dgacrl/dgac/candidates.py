"""Candidate generation and scoring of DGAC (paper Eq. comp_fm and Alg. 1 lines 3-6).

- ``sample_candidates``: ``N`` action chunks per failed state by integrating the composed velocity field
  ``v^(n) = v(a^tau, tau; h_t) + w_n [v(a^tau, tau; h~_t) - v(a^tau, tau; h_t)]`` (``flow.compose_velocity``)
  from Gaussian noise; both contexts share one batched policy forward per Euler step, over ``B * N`` rows.
- ``score_candidates``: ``o^_{t+H-1}^(n) = f(o_{t-H'+1:t}, a^(n))`` and ``V_{t+H-1}^(n) = V(o^^(n))``, with the
  wrist state of the predicted state read from its predicted effector tokens (``world_state``): V scores
  the state f predicts, effector included, as it was trained on measured states.
- ``draw_noise``: all random numbers of a batch of states, drawn state by state from one generator, so a
  state's candidates do not depend on how the states are batched. The dynamics noise is shared by the
  ``N`` candidates of a state, so their predictions differ only through their actions.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from torch import Tensor, nn

from dgacrl import keys
from dgacrl.geometry import CLOSURE, HAND_DIM
from dgacrl.models import flow
from dgacrl.world_state import effector_hands, wrist_from_effector


class CandidateNoise(NamedTuple):
    """Random inputs of DGAC for ``B`` states and ``N`` candidates (CPU or any device)."""

    w_n: Tensor  # [B, N] composition weights, U(w_low, w_high)
    eps_a: Tensor  # [B, N, H, A] policy noise (normalized action space)
    eps_z: Tensor  # [B, N, Lz, D] dynamics noise, visual tokens (the same for the N candidates of a state)
    eps_p: Tensor  # [B, N, Lp, H', 3] dynamics noise, points (the same for the N candidates of a state)
    u: Tensor  # [B] one uniform per state (random selection, V3)

    def to(self, device: torch.device | str) -> CandidateNoise:
        return CandidateNoise(*(t.to(device) for t in self))


def draw_noise(
    generator: torch.Generator,
    n_states: int,
    n_candidates: int,
    chunk: tuple[int, int],
    tokens: tuple[int, int],
    points: tuple[int, int],
    w_low: float = 0.1,
    w_high: float = 1.0,
) -> CandidateNoise:
    """``B = n_states`` states x ``N = n_candidates``: ``chunk = (H, A)``, ``tokens = (Lz, D)``, ``points = (Lp, H')``.

    For each state in order: ``w_n [N]`` (``flow.sample_composition_weights``), ``eps_a``, ``eps_z``, ``eps_p``,
    ``u`` from ``generator`` (CPU). Drawing per state keeps ``draw(B=2) == cat(draw(B=1), draw(B=1))``.
    """
    N = n_candidates
    per = []
    for _ in range(n_states):
        per.append((flow.sample_composition_weights(N, w_low, w_high, generator=generator),
                    torch.randn(N, *chunk, generator=generator),
                    torch.randn(*tokens, generator=generator).expand(N, *tokens),
                    torch.randn(points[0], points[1], 3, generator=generator).expand(N, points[0], points[1], 3),
                    torch.rand((), generator=generator)))
    if not per:
        return CandidateNoise(torch.zeros(0, N), torch.zeros(0, N, *chunk), torch.zeros(0, N, *tokens),
                              torch.zeros(0, N, points[0], points[1], 3), torch.zeros(0))
    return CandidateNoise(*(torch.stack(x) for x in zip(*per, strict=True)))


def sample_candidates(
    policy: nn.Module,
    h_t: TensorDictBase,
    h_tilde: TensorDictBase,
    w_n: Tensor,
    eps_a: Tensor,
    steps: int | None = None,
) -> Tensor:
    """Eq. comp_fm: ``h_t [B], h~_t [B]`` (encoded contexts), ``w_n [B, N]``, ``eps_a [B, N, H, A]`` -> ``[B, N, H, A]``.

    Row ``b * N + n`` of the integration is candidate ``n`` of state ``b`` (``policy.expand_context``); one
    ``policy.sample(..., velocity_fn=...)`` call integrates all ``B * N`` candidates (world-frame output).
    ``w_n = 0`` reproduces plain sampling under ``h_t``, ``w_n = 1`` under ``h~_t``.
    """
    B, N = w_n.shape
    if eps_a.shape[:2] != (B, N):
        raise ValueError(f"eps_a must be [{B}, {N}, H, A], got {tuple(eps_a.shape)}")
    h = policy.expand_context(h_t, N)
    both = torch.cat([h, policy.expand_context(h_tilde, N)], dim=0)  # [2BN]: current | reference
    w = w_n.reshape(B * N).to(eps_a.dtype)

    def composed_velocity(a: Tensor, tau: Tensor) -> Tensor:
        v_t, v_tilde = policy.velocity(torch.cat([a, a]), torch.cat([tau, tau]), both).chunk(2)
        return flow.compose_velocity(v_t.to(a.dtype), v_tilde.to(a.dtype), w)

    a = policy.sample(h, noise=eps_a.reshape(B * N, *eps_a.shape[2:]), steps=steps, velocity_fn=composed_velocity)
    return a.float().reshape(B, N, *a.shape[1:])


def score_candidates(
    dynamics: nn.Module,
    value: nn.Module,
    td: TensorDictBase,
    chunks: Tensor,
    eps_z: Tensor | None = None,
    eps_p: Tensor | None = None,
    steps: int | None = None,
    wrist_pose: str = "effector",
) -> Tensor:
    """Alg. 1 lines 4-5: predicted future value of each candidate, ``td [B]``, ``chunks [B, N, H, 20] -> [B, N]``.

    ``f`` predicts ``(z^, P^)`` of every candidate (the history encoded once per state); ``V`` scores them with
    the wrist state of the predicted effector tokens (``predicted_wrist``). ``eps_z [B, N, Lz, D]`` and
    ``eps_p [B, N, Lp, H', 3]`` fix the dynamics noise (both or neither); ``wrist_pose``: see ``predicted_wrist``.
    """
    noise = None if eps_z is None else (eps_z, eps_p)
    z_hat, p_hat = dynamics.predict(td, chunks, steps=steps, noise=noise)
    z_hat = z_hat.float()
    wrist = predicted_wrist(td, z_hat, chunks, wrist_pose)
    return value.score_predictions(td, z_hat, p_hat.float(), wrist=wrist).float()


#: where the pose of the predicted wrist comes from (``predicted_wrist``; ``DGACConfig.wrist_pose``)
WRIST_POSES = ("effector", "command")


def check_wrist_pose(name: str) -> str:
    if name not in WRIST_POSES:
        raise ValueError(f"Unknown wrist_pose={name!r}; choose one of {list(WRIST_POSES)} (docs/dgac.md).")
    return name


def reached_command(chunks: Tensor) -> Tensor:
    """``a_{t+H-2}`` of chunks ``[..., H, 20]`` -> ``[..., 20]``: the last command the controller has had a full
    control step to reach by t+H-1, the step of f's predicted endpoint (``a_0`` for a one-step chunk)."""
    return chunks[..., max(chunks.shape[-2] - 2, 0), :]


def predicted_wrist(td: TensorDictBase, z_hat: Tensor, chunks: Tensor, pose: str = "effector") -> Tensor:
    """``s^_{t+H-1} [B, N, 20]`` of the predicted states ``z_hat [B, N, Lz, D]``: their effector tokens (the last
    slots, found by category in the current state ``td``) decoded by ``world_state.wrist_from_effector``.
    ``pose="command"`` keeps only the decoded closures and takes the hands' poses from the chunk's command
    ``a_{t+H-2}``, the last one the controller has had a full control step to reach by t+H-1 (measured on
    Box/Franka: 0.7 cm from the real wrist, against 1.9-2.6 cm for f's effector; the measured closure, which
    depends on what the fingers close on, stays f's; docs/results.md).

    Token layouts without ``world_state`` effector tokens (``D != TOKEN_DIM``, e.g. DINO features) cannot be
    decoded; they fall back to each candidate's last command ``chunks[:, :, -1]``, which is where the wrist
    is sent but not its measured closure (a hand closed on an object measures less than the command)."""
    check_wrist_pose(pose)
    hands = effector_hands(td[keys.TOKENS])
    if hands == 0:
        return chunks[:, :, -1]
    wrist = wrist_from_effector(z_hat, hands)
    if pose == "command":
        closure = wrist[..., [CLOSURE, HAND_DIM + CLOSURE]]
        wrist = reached_command(chunks).to(wrist.dtype).clone()
        wrist[..., [CLOSURE, HAND_DIM + CLOSURE]] = closure
    return wrist
