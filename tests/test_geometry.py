"""Tests for dgacrl.geometry: 6D rotations, quaternions, 20-D action packing, NumPy twins."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from dgacrl import geometry as g

torch.set_num_threads(1)


def _random_quats(n: int, seed: int = 0, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    q = torch.randn(n, 4, generator=gen, dtype=dtype)
    return q / q.norm(dim=-1, keepdim=True)


def _random_rotations(n: int = 1000, seed: int = 0, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    return g.matrix_from_quat(_random_quats(n, seed, dtype))


def _assert_rotations(R: torch.Tensor, atol: float) -> None:
    eye = torch.eye(3, dtype=R.dtype).expand_as(R)
    assert torch.allclose(R.transpose(-1, -2) @ R, eye, atol=atol)
    assert torch.allclose(torch.linalg.det(R), torch.ones(R.shape[:-2], dtype=R.dtype), atol=atol)


def test_layout_constants() -> None:
    assert (g.HAND_DIM, g.ACTION_DIM, g.NUM_HANDS) == (10, 20, 2)
    idx = torch.arange(10)
    assert idx[g.POS].tolist() == [0, 1, 2]
    assert idx[g.ROT].tolist() == [3, 4, 5, 6, 7, 8]
    assert g.CLOSURE == 9


def test_rot6d_is_first_two_columns() -> None:
    R = _random_rotations(5)
    d6 = g.rot6d_from_matrix(R)
    assert d6.shape == (5, 6)
    assert torch.equal(d6[:, :3], R[:, :, 0]) and torch.equal(d6[:, 3:], R[:, :, 1])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matrix_rot6d_round_trip(dtype: torch.dtype) -> None:
    R = _random_rotations(1000, dtype=dtype)
    R2 = g.matrix_from_rot6d(g.rot6d_from_matrix(R))
    assert R2.dtype == dtype
    assert (R2 - R).abs().max() < 1e-5


def test_matrix_from_rot6d_arbitrary_inputs_orthonormal() -> None:
    gen = torch.Generator().manual_seed(1)
    d6 = torch.randn(10, 100, 6, generator=gen, dtype=torch.float64) * 3.0
    R = g.matrix_from_rot6d(d6)
    assert R.shape == (10, 100, 3, 3)
    _assert_rotations(R, atol=1e-10)
    # first column is the normalized a1; second lies in span(a1, a2) with positive a2 component
    a1 = d6[..., :3] / d6[..., :3].norm(dim=-1, keepdim=True)
    assert torch.allclose(R[..., :, 0], a1, atol=1e-12)
    assert ((R[..., :, 1] * d6[..., 3:]).sum(-1) > 0).all()


def test_matrix_from_rot6d_gradcheck() -> None:
    gen = torch.Generator().manual_seed(2)
    d6 = torch.randn(4, 6, generator=gen, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(g.matrix_from_rot6d, (d6,))


def test_degenerate_rot6d_raises() -> None:
    d6 = torch.randn(5, 6, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    d6[1, :3] = 0.0  # zero a1
    d6[3, 3:] = -2.5 * d6[3, :3]  # a2 parallel to a1
    with pytest.raises(ValueError, match=r"degenerate.*\[\(1,\), \(3,\)\]"):
        g.matrix_from_rot6d(d6)
    with pytest.raises(ValueError, match=r"degenerate.*\[\(1,\), \(3,\)\]"):
        g.matrix_from_rot6d_np(d6.numpy())
    with pytest.raises(ValueError, match="degenerate"):
        g.matrix_from_rot6d(torch.zeros(6))
    # float32 exactly-parallel input leaves a rounding residual > eps; it must still be caught
    a1 = torch.randn(200, 3, generator=torch.Generator().manual_seed(4))
    with pytest.raises(ValueError, match=r"degenerate.*\(and 192 more\)"):
        g.matrix_from_rot6d(torch.cat([a1, 7.0 * a1], -1))
    # check=False returns finite values instead of raising
    assert torch.isfinite(g.matrix_from_rot6d(d6, check=False)).all()


def test_quat_convention_matches_mujoco() -> None:
    # 90 deg about z maps x -> y
    h = math.sqrt(0.5)
    R = g.matrix_from_quat(torch.tensor([h, 0.0, 0.0, h], dtype=torch.float64))
    assert torch.allclose(R @ torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
                          torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), atol=1e-12)
    mujoco = pytest.importorskip("mujoco")
    q = _random_quats(20, seed=5).numpy()
    for qi in q:
        m = np.zeros(9)
        mujoco.mju_quat2Mat(m, qi)
        assert np.allclose(m.reshape(3, 3), g.matrix_from_quat_np(qi), atol=1e-12)


def test_quat_round_trip_up_to_sign() -> None:
    q = _random_quats(1000, seed=6)
    # hard cases for a naive trace formula: 180 deg turns (w = 0) and near-identity
    special = torch.tensor([[0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 1, 1, 0], [1, 0, 0, 0],
                            [1e-9, 0.6, 0.0, 0.8], [-1, 1e-7, 0, 0]], dtype=torch.float64)
    q = torch.cat([q, special / special.norm(dim=-1, keepdim=True)])
    q2 = g.quat_from_matrix(g.matrix_from_quat(q))
    assert (q2[:, 0] >= 0).all()
    assert torch.allclose(q2.norm(dim=-1), torch.ones(len(q), dtype=torch.float64), atol=1e-12)
    err = torch.minimum((q2 - q).abs().amax(-1), (q2 + q).abs().amax(-1))
    assert err.max() < 1e-9
    # and matrix -> quat -> matrix
    R = g.matrix_from_quat(q)
    assert (g.matrix_from_quat(g.quat_from_matrix(R)) - R).abs().max() < 1e-9


def test_pack_unpack_hand_round_trip() -> None:
    R = _random_rotations(50, seed=7)
    gen = torch.Generator().manual_seed(13)
    pos = torch.randn(50, 3, generator=gen, dtype=torch.float64)
    c = torch.rand(50, generator=gen, dtype=torch.float64)
    h = g.pack_hand(pos, R, c)
    assert h.shape == (50, 10)
    assert torch.equal(h[:, g.POS], pos) and torch.equal(h[:, g.CLOSURE], c)
    pos2, R2, c2 = g.unpack_hand(h)
    assert torch.equal(pos2, pos) and torch.equal(c2, c)
    assert (R2 - R).abs().max() < 1e-12
    # scalar closure is broadcast
    assert torch.all(g.pack_hand(pos, R, 0.25)[:, 9] == 0.25)


def test_pack_action_two_hands_and_duplication() -> None:
    R = _random_rotations(8, seed=8).reshape(2, 4, 3, 3)
    gen = torch.Generator().manual_seed(14)
    pos = torch.randn(2, 4, 3, generator=gen, dtype=torch.float64)
    c = torch.rand(2, 4, generator=gen, dtype=torch.float64)
    h0 = g.pack_hand(pos, R, c)
    h1 = h0 + 1.0
    a = g.pack_action([h0, h1])
    assert a.shape == (2, 4, 20)
    u0, u1 = g.unpack_action(a)
    assert torch.equal(u0, h0) and torch.equal(u1, h1)
    assert torch.equal(g.hand_slot(a, 1), a[..., 10:20])
    single = g.pack_action([h0])
    assert torch.equal(single[..., :10], h0) and torch.equal(single[..., 10:], h0)
    with pytest.raises(ValueError, match="1 or 2 hands"):
        g.pack_action([h0, h0, h0])
    with pytest.raises(ValueError, match="0 or 1"):
        g.hand_slot(a, 2)
    with pytest.raises(ValueError, match="trailing dim of 10"):
        g.pack_action([a])


def test_normalize_action() -> None:
    gen = torch.Generator().manual_seed(9)
    a = torch.randn(30, 20, generator=gen, dtype=torch.float64) * 2
    out = g.normalize_action(a)
    assert out.shape == a.shape and out.data_ptr() != a.data_ptr()
    for k in range(2):
        h = out[:, 10 * k : 10 * k + 10]
        assert torch.equal(h[:, :3], a[:, 10 * k : 10 * k + 3])
        assert ((h[:, 9] >= 0) & (h[:, 9] <= 1)).all()
        assert torch.allclose(h[:, 9], a[:, 10 * k + 9].clamp(0, 1))
        _assert_rotations(g.matrix_from_rot6d(h[:, 3:9]), atol=1e-12)
        assert torch.allclose(h[:, 3:6].norm(dim=-1), torch.ones(30, dtype=torch.float64))
        assert torch.allclose((h[:, 3:6] * h[:, 6:9]).sum(-1), torch.zeros(30, dtype=torch.float64), atol=1e-12)
    # idempotent on already-valid actions
    assert torch.allclose(g.normalize_action(out), out, atol=1e-12)


def test_pose_distance() -> None:
    R = _random_rotations(6, seed=10)
    angle = torch.tensor([0.0, 0.3, 1.0, 2.0, 3.0, math.pi], dtype=torch.float64)
    gen = torch.Generator().manual_seed(12)
    axis = torch.nn.functional.normalize(torch.randn(6, 3, generator=gen, dtype=torch.float64), dim=-1)
    q = torch.cat([torch.cos(angle / 2)[:, None], torch.sin(angle / 2)[:, None] * axis], -1)
    Rb = R @ g.matrix_from_quat(q)  # relative rotation of known angle
    pa, pb = torch.zeros(6, 3, dtype=torch.float64), torch.zeros(6, 3, dtype=torch.float64)
    pb[:, 0] = torch.arange(6, dtype=torch.float64)
    ha, hb = g.pack_hand(pa, R, 0.5), g.pack_hand(pb, Rb, 0.5)
    t, ang = g.pose_distance(ha, hb)
    assert t.shape == (6,) and torch.allclose(t, pb[:, 0])
    assert torch.allclose(ang, angle, atol=1e-7)
    t2, ang2 = g.pose_distance(g.pack_action([ha, hb]), g.pack_action([hb, hb]))
    assert t2.shape == (6, 2) and torch.allclose(t2[:, 0], t) and torch.all(t2[:, 1] == 0)
    assert torch.allclose(ang2[:, 0], angle, atol=1e-7) and ang2[:, 1].abs().max() < 1e-7


def test_numpy_twins_agree_with_torch() -> None:
    gen = torch.Generator().manual_seed(11)
    q = torch.randn(7, 9, 4, generator=gen, dtype=torch.float64)
    R = g.matrix_from_quat(q)
    assert np.allclose(g.matrix_from_quat_np(q.numpy()), R.numpy(), atol=1e-6)
    assert np.allclose(g.quat_from_matrix_np(R.numpy()), g.quat_from_matrix(R).numpy(), atol=1e-6)
    d6 = torch.randn(7, 9, 6, generator=gen, dtype=torch.float64)
    assert np.allclose(g.matrix_from_rot6d_np(d6.numpy()), g.matrix_from_rot6d(d6).numpy(), atol=1e-6)
    assert np.allclose(g.rot6d_from_matrix_np(R.numpy()), g.rot6d_from_matrix(R).numpy(), atol=1e-6)
    pos = torch.randn(7, 9, 3, generator=gen, dtype=torch.float64)
    c = torch.rand(7, 9, generator=gen, dtype=torch.float64)
    h_np = g.pack_hand_np(pos.numpy(), R.numpy(), c.numpy())
    h = g.pack_hand(pos, R, c)
    assert h_np.dtype == np.float64 and np.allclose(h_np, h.numpy(), atol=1e-6)
    for x_np, x in zip(g.unpack_hand_np(h_np), g.unpack_hand(h)):
        assert np.allclose(x_np, x.numpy(), atol=1e-6)
    a_np, a = g.pack_action_np([h_np, 2 * h_np]), g.pack_action([h, 2 * h])
    assert a_np.shape == (7, 9, 20) and np.allclose(a_np, a.numpy(), atol=1e-6)
    assert np.allclose(g.pack_action_np([h_np]), g.pack_action([h]).numpy(), atol=1e-6)
    for x_np, x in zip(g.unpack_action_np(a_np), g.unpack_action(a)):
        assert np.allclose(x_np, x.numpy(), atol=1e-6)
