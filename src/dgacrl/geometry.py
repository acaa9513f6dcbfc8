"""Embodiment-agnostic action / wrist-state representation (paper Sec. "Embodiment-Agnostic Representations").

Each action is ``a_t = [xi_t, c_t]`` per hand: ``xi_t`` in SE(3) is the absolute wrist pose in the world
frame and ``c_t`` in [0, 1] the hand closure. Rotations use the continuous 6D representation of
Zhou et al. 2019 (the first two columns of the rotation matrix). Two hands give a 20-D vector::

    hand k occupies a[10k : 10k + 10]   (k = 0, 1)
    within a hand:  [0:3] position, [3:9] 6D rotation, [9] closure

Single-arm robots duplicate their hand into the unused slot (``pack_action`` with one hand).
The wrist state ``s_t`` uses the same layout.

Quaternions follow MuJoCo: ``(w, x, y, z)``, unit norm, rotating body-frame vectors into the world frame.
Torch functions are batched over leading dims and differentiable; the ``*_np`` twins are float64 NumPy
versions for the simulator hot path.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

HAND_DIM = 10
NUM_HANDS = 2
ACTION_DIM = NUM_HANDS * HAND_DIM  # 20
POS = slice(0, 3)
ROT = slice(3, 9)
CLOSURE = 9

# Parallel 6D inputs leave a rounding residual of a few ulp * |a2| after Gram-Schmidt; treat any
# residual below this many ulp (relative to |a2|) as degenerate too, on top of the absolute ``eps``.
_PARALLEL_ULPS = 64.0


# ---------------------------------------------------------------------------------------------------
# Torch: 6D rotation representation
# ---------------------------------------------------------------------------------------------------


def rot6d_from_matrix(R: Tensor) -> Tensor:
    """``[..., 3, 3] -> [..., 6]``: first two columns of ``R``, ``[R[..., :, 0], R[..., :, 1]]`` (Zhou et al.)."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def _degenerate_message(indices: list[tuple[int, ...]]) -> str:
    shown = indices[:8]
    more = f" (and {len(indices) - len(shown)} more)" if len(indices) > len(shown) else ""
    return f"degenerate 6D rotation: the two 3-vectors are zero or parallel at indices {shown}{more}"


def _is_tracing() -> bool:
    compiling = getattr(getattr(torch, "compiler", None), "is_compiling", None)
    return torch.jit.is_tracing() or torch.jit.is_scripting() or bool(compiling and compiling())


def matrix_from_rot6d(d6: Tensor, eps: float = 1e-8, check: bool = True) -> Tensor:
    """``[..., 6] -> [..., 3, 3]``: Gram-Schmidt of the two 3-vectors (Zhou et al. 2019, Sec. 4.2).

    ``b1 = a1/|a1|``, ``b2 = u2/|u2|`` with ``u2 = a2 - (b1.a2) b1``, ``b3 = b1 x b2``; ``R = [b1 b2 b3]``.
    With ``check`` (skipped while tracing/compiling) raises ValueError if ``|a1| < eps`` or
    ``|u2| < max(eps, 64 ulp * |a2|)``; otherwise norms are clamped to ``eps`` to avoid division by zero.
    """
    if d6.shape[-1] != 6:
        raise ValueError(f"matrix_from_rot6d expects a trailing dim of 6, got shape {tuple(d6.shape)}")
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    n1 = torch.linalg.vector_norm(a1, dim=-1, keepdim=True)
    b1 = a1 / n1.clamp_min(eps)
    u2 = a2 - (b1 * a2).sum(-1, keepdim=True) * b1
    n2 = torch.linalg.vector_norm(u2, dim=-1, keepdim=True)
    if check and not _is_tracing():
        with torch.no_grad():
            rtol = _PARALLEL_ULPS * torch.finfo(d6.dtype).eps
            tol2 = torch.clamp(rtol * torch.linalg.vector_norm(a2, dim=-1), min=eps)
            bad = (n1[..., 0] < eps) | (n2[..., 0] < tol2) | ~torch.isfinite(d6).all(-1)
            if bool(bad.any()):
                idx = [tuple(int(i) for i in row) for row in torch.nonzero(bad).tolist()]
                raise ValueError(_degenerate_message(idx))
    b2 = u2 / n2.clamp_min(eps)
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack([b1, b2, b3], dim=-1)


# ---------------------------------------------------------------------------------------------------
# Torch: quaternions (MuJoCo convention w, x, y, z)
# ---------------------------------------------------------------------------------------------------


def matrix_from_quat(q: Tensor) -> Tensor:
    """``[..., 4] (w, x, y, z) -> [..., 3, 3]``; ``q`` is normalized first (MuJoCo ``mju_quat2Mat``)."""
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def quat_from_matrix(R: Tensor) -> Tensor:
    """``[..., 3, 3] -> [..., 4] (w, x, y, z)``, unit norm, canonical sign ``w >= 0``.

    Shepperd's method: of the four algebraically equivalent formulas, each sample uses the one whose
    pivot (``4 w^2``, ``4 x^2``, ``4 y^2`` or ``4 z^2``) is largest, so no division by a small number.
    """
    m00, m01, m02 = R[..., 0, 0], R[..., 0, 1], R[..., 0, 2]
    m10, m11, m12 = R[..., 1, 0], R[..., 1, 1], R[..., 1, 2]
    m20, m21, m22 = R[..., 2, 0], R[..., 2, 1], R[..., 2, 2]
    pivots = torch.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    )  # [..., 4] = 4 * (w^2, x^2, y^2, z^2)
    # candidate k (rows) is 4 * q_k * q, i.e. proportional to q with scale 4 q_k
    cands = torch.stack(
        [
            torch.stack([pivots[..., 0], m21 - m12, m02 - m20, m10 - m01], dim=-1),
            torch.stack([m21 - m12, pivots[..., 1], m10 + m01, m02 + m20], dim=-1),
            torch.stack([m02 - m20, m10 + m01, pivots[..., 2], m12 + m21], dim=-1),
            torch.stack([m10 - m01, m20 + m02, m21 + m12, pivots[..., 3]], dim=-1),
        ],
        dim=-2,
    )  # [..., 4, 4]
    best = pivots.argmax(dim=-1)  # [...]
    q = torch.gather(cands, -2, best[..., None, None].expand(best.shape + (1, 4))).squeeze(-2)
    q = q / torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


# ---------------------------------------------------------------------------------------------------
# Torch: packing
# ---------------------------------------------------------------------------------------------------


def pack_hand(pos: Tensor, R: Tensor, closure: Tensor | float) -> Tensor:
    """``pos [..., 3], R [..., 3, 3], closure [...] -> [..., 10]`` = ``[pos, rot6d(R), closure]``."""
    c = torch.as_tensor(closure, dtype=pos.dtype, device=pos.device).expand(pos.shape[:-1])
    return torch.cat([pos, rot6d_from_matrix(R), c[..., None]], dim=-1)


def unpack_hand(x: Tensor, check: bool = True) -> tuple[Tensor, Tensor, Tensor]:
    """``[..., 10] -> (pos [..., 3], R [..., 3, 3], closure [...])``; ``R`` via Gram-Schmidt."""
    if x.shape[-1] != HAND_DIM:
        raise ValueError(f"unpack_hand expects a trailing dim of {HAND_DIM}, got shape {tuple(x.shape)}")
    return x[..., POS], matrix_from_rot6d(x[..., ROT], check=check), x[..., CLOSURE]


def pack_action(hands: Sequence[Tensor]) -> Tensor:
    """``1 or 2 x [..., 10] -> [..., 20]``; a single hand is duplicated into both slots (single-arm robots)."""
    if len(hands) not in (1, 2):
        raise ValueError(f"pack_action expects 1 or 2 hands, got {len(hands)}")
    for h in hands:
        if h.shape[-1] != HAND_DIM:
            raise ValueError(f"each hand must have a trailing dim of {HAND_DIM}, got shape {tuple(h.shape)}")
    h0, h1 = (hands[0], hands[0]) if len(hands) == 1 else (hands[0], hands[1])
    return torch.cat([h0, h1], dim=-1)


def unpack_action(a: Tensor) -> tuple[Tensor, Tensor]:
    """``[..., 20] -> (hand0 [..., 10], hand1 [..., 10])``."""
    return hand_slot(a, 0), hand_slot(a, 1)


#: The closure entries of both hands in an action ``[20]``.
CLOSURES = tuple(k * HAND_DIM + CLOSURE for k in range(NUM_HANDS))


def close_hands(action, closure: float = 1.0):
    """``[..., 20]`` (ndarray or tensor) -> a copy with both hands' closure set to ``closure`` (1: closed)."""
    out = action.copy() if isinstance(action, np.ndarray) else action.clone()
    out[..., list(CLOSURES)] = closure
    return out


def hand_slot(a: Tensor, k: int) -> Tensor:
    """``[..., 20] -> [..., 10]``: hand ``k`` in ``{0, 1}``, i.e. ``a[..., 10k : 10k + 10]``."""
    if a.shape[-1] != ACTION_DIM:
        raise ValueError(f"expected an action with trailing dim {ACTION_DIM}, got shape {tuple(a.shape)}")
    if k not in range(NUM_HANDS):
        raise ValueError(f"hand index must be 0 or 1, got {k}")
    return a[..., k * HAND_DIM : (k + 1) * HAND_DIM]


def normalize_action(a: Tensor) -> Tensor:
    """``[..., 20] -> [..., 20]`` (new tensor): re-orthonormalize both 6D blocks, clamp closures to [0, 1]."""
    if a.shape[-1] != ACTION_DIM:
        raise ValueError(f"expected an action with trailing dim {ACTION_DIM}, got shape {tuple(a.shape)}")
    h = a.reshape(a.shape[:-1] + (NUM_HANDS, HAND_DIM))
    rot = rot6d_from_matrix(matrix_from_rot6d(h[..., ROT]))
    c = h[..., CLOSURE : CLOSURE + 1].clamp(0.0, 1.0)
    return torch.cat([h[..., POS], rot, c], dim=-1).reshape(a.shape)


def pose_distance(a: Tensor, b: Tensor) -> tuple[Tensor, Tensor]:
    """Per-hand ``(translation L2, geodesic rotation angle in [0, pi])``.

    ``[..., 20] x2 -> ([..., 2], [..., 2])`` for actions, ``[..., 10] x2 -> ([...], [...])`` for one hand.
    Angle of ``Ra^T Rb`` via ``atan2(|vee(skew)|, (tr - 1)/2)`` (stable near 0 and pi, unlike ``acos``).
    """
    n = a.shape[-1]
    if n not in (HAND_DIM, ACTION_DIM) or b.shape[-1] != n:
        raise ValueError(f"pose_distance expects matching trailing dims of 10 or 20, got {a.shape}, {b.shape}")
    if n == ACTION_DIM:
        a = a.reshape(a.shape[:-1] + (NUM_HANDS, HAND_DIM))
        b = b.reshape(b.shape[:-1] + (NUM_HANDS, HAND_DIM))
    trans = torch.linalg.vector_norm(a[..., POS] - b[..., POS], dim=-1)
    Rrel = matrix_from_rot6d(a[..., ROT]).transpose(-1, -2) @ matrix_from_rot6d(b[..., ROT])
    cos = (Rrel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2
    skew = torch.stack(
        [Rrel[..., 2, 1] - Rrel[..., 1, 2], Rrel[..., 0, 2] - Rrel[..., 2, 0], Rrel[..., 1, 0] - Rrel[..., 0, 1]],
        dim=-1,
    )
    sin = torch.linalg.vector_norm(skew, dim=-1) / 2
    return trans, torch.atan2(sin, cos)


# ---------------------------------------------------------------------------------------------------
# NumPy twins (float64)
# ---------------------------------------------------------------------------------------------------


def rot6d_from_matrix_np(R: np.ndarray) -> np.ndarray:
    """``[..., 3, 3] -> [..., 6]`` (NumPy twin of ``rot6d_from_matrix``)."""
    R = np.asarray(R, dtype=np.float64)
    return np.concatenate([R[..., :, 0], R[..., :, 1]], axis=-1)


def matrix_from_rot6d_np(d6: np.ndarray, eps: float = 1e-8, check: bool = True) -> np.ndarray:
    """``[..., 6] -> [..., 3, 3]`` Gram-Schmidt (NumPy twin of ``matrix_from_rot6d``, same ValueError)."""
    d6 = np.asarray(d6, dtype=np.float64)
    if d6.shape[-1] != 6:
        raise ValueError(f"matrix_from_rot6d expects a trailing dim of 6, got shape {d6.shape}")
    a1, a2 = d6[..., 0:3], d6[..., 3:6]
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    b1 = a1 / np.maximum(n1, eps)
    u2 = a2 - np.sum(b1 * a2, axis=-1, keepdims=True) * b1
    n2 = np.linalg.norm(u2, axis=-1, keepdims=True)
    if check:
        tol2 = np.maximum(_PARALLEL_ULPS * np.finfo(np.float64).eps * np.linalg.norm(a2, axis=-1), eps)
        bad = (n1[..., 0] < eps) | (n2[..., 0] < tol2) | ~np.isfinite(d6).all(-1)
        if bad.any():
            raise ValueError(_degenerate_message([tuple(int(i) for i in row) for row in np.argwhere(bad)]))
    b2 = u2 / np.maximum(n2, eps)
    return np.stack([b1, b2, np.cross(b1, b2)], axis=-1)


def matrix_from_quat_np(q: np.ndarray) -> np.ndarray:
    """``[..., 4] (w, x, y, z) -> [..., 3, 3]`` (NumPy twin of ``matrix_from_quat``)."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    w, x, y, z = np.moveaxis(q, -1, 0)
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return np.stack(rows, axis=-1).reshape(q.shape[:-1] + (3, 3))


def quat_from_matrix_np(R: np.ndarray) -> np.ndarray:
    """``[..., 3, 3] -> [..., 4] (w, x, y, z)``, ``w >= 0`` (NumPy twin of ``quat_from_matrix``, Shepperd)."""
    R = np.asarray(R, dtype=np.float64)
    m = [[R[..., i, j] for j in range(3)] for i in range(3)]
    tr = [1 + m[0][0] + m[1][1] + m[2][2], 1 + m[0][0] - m[1][1] - m[2][2]]
    tr += [1 - m[0][0] + m[1][1] - m[2][2], 1 - m[0][0] - m[1][1] + m[2][2]]
    d21, d02, d10 = m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1]
    s10, s02, s21 = m[1][0] + m[0][1], m[0][2] + m[2][0], m[2][1] + m[1][2]
    cands = np.stack(
        [
            np.stack([tr[0], d21, d02, d10], axis=-1),
            np.stack([d21, tr[1], s10, s02], axis=-1),
            np.stack([d02, s10, tr[2], s21], axis=-1),
            np.stack([d10, s02, s21, tr[3]], axis=-1),
        ],
        axis=-2,
    )
    best = np.argmax(np.stack(tr, axis=-1), axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def pack_hand_np(pos: np.ndarray, R: np.ndarray, closure: np.ndarray | float) -> np.ndarray:
    """``pos [..., 3], R [..., 3, 3], closure [...] -> [..., 10]`` (NumPy twin of ``pack_hand``)."""
    pos = np.asarray(pos, dtype=np.float64)
    c = np.broadcast_to(np.asarray(closure, dtype=np.float64), pos.shape[:-1])
    return np.concatenate([pos, rot6d_from_matrix_np(R), c[..., None]], axis=-1)


def unpack_hand_np(x: np.ndarray, check: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``[..., 10] -> (pos [..., 3], R [..., 3, 3], closure [...])`` (NumPy twin of ``unpack_hand``)."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1] != HAND_DIM:
        raise ValueError(f"unpack_hand expects a trailing dim of {HAND_DIM}, got shape {x.shape}")
    return x[..., POS], matrix_from_rot6d_np(x[..., ROT], check=check), x[..., CLOSURE]


def pack_action_np(hands: Sequence[np.ndarray]) -> np.ndarray:
    """``1 or 2 x [..., 10] -> [..., 20]``, single hand duplicated (NumPy twin of ``pack_action``)."""
    if len(hands) not in (1, 2):
        raise ValueError(f"pack_action expects 1 or 2 hands, got {len(hands)}")
    hs = [np.asarray(h, dtype=np.float64) for h in hands]
    for h in hs:
        if h.shape[-1] != HAND_DIM:
            raise ValueError(f"each hand must have a trailing dim of {HAND_DIM}, got shape {h.shape}")
    return np.concatenate([hs[0], hs[-1]], axis=-1)


def unpack_action_np(a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``[..., 20] -> (hand0 [..., 10], hand1 [..., 10])`` (NumPy twin of ``unpack_action``)."""
    a = np.asarray(a, dtype=np.float64)
    if a.shape[-1] != ACTION_DIM:
        raise ValueError(f"expected an action with trailing dim {ACTION_DIM}, got shape {a.shape}")
    return a[..., :HAND_DIM], a[..., HAND_DIM:]
