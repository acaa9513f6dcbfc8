"""The frame of the reference context ``h~_t`` (paper Eq. comp_fm): express ``o~_t`` in the failed state's frame.

With ``similarity="relative"`` the retrieved reference ``o~_t`` may come from another scene layout: the
similarity certified its *hand-relative* object positions, not its absolute ones. Encoding ``h~_t`` from the
reference as recorded would pull the composed field ``v(h_t) + w_n (v(h~_t) - v(h_t))`` toward the other
layout's absolute positions. ``translate_window`` moves every world position of the reference window by
``delta = p_0(o_t) - p_0(o~_t)`` (hand-0 wrist positions at ``t``, ``reference_delta``), so its hand sits where
the failed state's hand is and its objects keep their hand-relative positions. Rotations are not aligned
(the tasks randomize yaw only mildly, docs/dgac.md).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor

from dgacrl import keys
from dgacrl.geometry import HAND_DIM, NUM_HANDS, POS
from dgacrl.world_state import TOKEN_POSITION, object_token_mask

#: ``DGACConfig.reference_frame``: "failed" = ``h~_t`` encoded from the reference translated into the failed
#: state's frame (``translate_window``) so that its hand sits on the failed state's hand, "object" = translated
#: so that the object nearest the failed state's hand sits on that object (``object_delta``: the reference's
#: hand keeps its pose *relative to the object*, where the successful trajectory had it), "absolute" = from the
#: reference as recorded (world frame).
REFERENCE_FRAMES = ("failed", "object", "absolute")

#: 20-D wrist / action keys (``geometry`` layout: hand ``k`` at ``[10k : 10k + 10]``, position first)
HAND_KEYS = (keys.WRIST, keys.HIST_WRIST, keys.ACTION_CHUNK, keys.ORIGINAL_ACTION)
#: token keys ``[..., Lz, D]`` (position ``[0:3]``) and the mask of their real tokens
TOKEN_KEYS = ((keys.TOKENS, keys.TOKEN_MASK), (keys.HIST_TOKENS, keys.HIST_TOKEN_MASK),
              (keys.FUTURE_TOKENS, keys.TOKEN_MASK))
#: point keys ``[..., Lp, H', 3]`` (every entry a world position)
POINT_KEYS = (keys.POINTS, keys.FUTURE_POINTS)
#: what the policy encoder reads of a window (``PolicyModel.encode``), plus ``wrist_state`` for ``delta``
ENCODER_KEYS = (keys.HIST_WRIST, keys.HIST_TOKENS, keys.HIST_TOKEN_MASK, keys.WRIST, keys.TOKENS, keys.TOKEN_MASK,
                keys.INSTRUCTION_ID, keys.LANG)


def check_reference_frame(name: str) -> str:
    """``name`` if it is one of ``REFERENCE_FRAMES``, else ``ValueError`` listing the valid ones."""
    if name not in REFERENCE_FRAMES:
        raise ValueError(f"unknown DGAC reference_frame {name!r}; valid: {list(REFERENCE_FRAMES)} (failed: the "
                         "reference is translated into the failed state's frame; absolute: as recorded)")
    return name


def _per_row(delta: Tensor, x: Tensor) -> Tensor:
    """``delta [B, 3]`` viewed as ``[B, 1, ..., 1, 3]`` to broadcast over ``x [B, ..., 3]``, in ``x``'s dtype."""
    return delta.to(dtype=x.dtype, device=x.device).reshape(delta.shape[0], *([1] * (x.ndim - 2)), 3)


def hand0_position(wrist: Tensor) -> Tensor:
    """``s [B, 20] -> [B, 3]``: the wrist position of hand slot 0 (``geometry`` layout)."""
    return wrist[..., POS]


def reference_delta(wrist_t: Tensor, wrist_ref: Tensor) -> Tensor:
    """``delta [B, 3] = p_0(s_t) - p_0(s~_t)`` from the wrist states ``s_t [B, 20]`` (failed) and ``s~_t [B, 20]``
    (reference) at ``t``: the translation that puts the reference's hand 0 on the failed state's."""
    return hand0_position(wrist_t).float() - hand0_position(wrist_ref).float()


def hand_object_distance(td: TensorDictBase) -> Tensor:
    """``[B, Lz]``: the distance (m) of hand 0 (``wrist_state``) to each real object token of ``td [B]``
    (``tokens``, ``token_mask``); ``inf`` for the other tokens."""
    obj = object_token_mask(td[keys.TOKENS], td[keys.TOKEN_MASK])
    pos = td[keys.TOKENS][..., TOKEN_POSITION].float()
    return (pos - hand0_position(td[keys.WRIST]).float()[:, None]).norm(dim=-1).masked_fill(~obj, float("inf"))


def object_delta(td: TensorDictBase, ref: TensorDictBase) -> Tensor:
    """``delta [B, 3] = x_k(o_t) - x_k(o~_t)``: the translation that puts the reference's object ``k`` on the failed
    state's, with ``k`` the real object token of ``td`` (failed states ``[B]``: ``tokens``, ``token_mask``,
    ``wrist_state``) nearest to its hand 0; ``ref`` the references ``[B]`` (same token layout). Where ``k`` is no
    real object of the reference (or a state has no object) the hands are aligned instead (``reference_delta``)."""
    obj_t = object_token_mask(td[keys.TOKENS], td[keys.TOKEN_MASK])
    obj_r = object_token_mask(ref[keys.TOKENS], ref[keys.TOKEN_MASK])
    pos_t, pos_r = td[keys.TOKENS][..., TOKEN_POSITION].float(), ref[keys.TOKENS][..., TOKEN_POSITION].float()
    k = hand_object_distance(td).argmin(dim=1)
    rows = torch.arange(len(k), device=k.device)
    ok = obj_t[rows, k] & obj_r[rows, k]
    delta = pos_t[rows, k] - pos_r[rows, k]
    return torch.where(ok[:, None], delta, reference_delta(td[keys.WRIST], ref[keys.WRIST]))


def frame_delta(frame: str, td: TensorDictBase, ref: TensorDictBase) -> Tensor:
    """``delta [B, 3]`` of ``reference_frame`` ``frame`` ("failed": ``reference_delta``, "object": ``object_delta``)
    between failed states ``td [B]`` and references ``ref [B]``."""
    if frame == "failed":
        return reference_delta(td[keys.WRIST], ref[keys.WRIST])
    if frame == "object":
        return object_delta(td, ref)
    raise ValueError(f"reference_frame {frame!r} has no translation (absolute keeps the reference as recorded)")


def translate_window(td: TensorDictBase, delta: Tensor) -> TensorDictBase:
    """Windows ``td [B]`` translated by ``delta [B, 3]`` (m, world frame) -> a new TensorDict ``[B]``.

    Moves, where present: the positions ``[0:3]`` and ``[10:13]`` of both hand slots of ``wrist_state [B, 20]``,
    ``hist_wrist [B, H', 20]``, ``action_chunk [B, H, 20]`` and ``original_action_chunk [B, H, 20]``; the
    positions ``[0:3]`` of the *real* tokens (object and effector alike) of ``tokens [B, Lz, D]`` (mask
    ``token_mask``), ``hist_tokens [B, H', Lz, D]`` (``hist_token_mask``) and ``future_tokens [B, Lz, D]``
    (``token_mask``); every point of ``points`` and ``future_points [B, Lp, H', 3]``. Rotations, closures,
    half-extents, categories, articulations, masks, visibilities and all other keys are kept; ``td`` is not
    modified. Tokens must carry their world position in ``[0:3]`` (the simulator's, ``world_state``).
    """
    if delta.shape != (td.batch_size[0], 3):
        raise ValueError(f"translate_window needs delta [{td.batch_size[0]}, 3], got {tuple(delta.shape)}")
    out = td.copy()  # shallow: the moved keys get new tensors, the others are shared
    present = td.keys()
    for key in HAND_KEYS:
        if key in present:
            x = td[key].clone()
            hands = x.view(*x.shape[:-1], NUM_HANDS, HAND_DIM)
            hands[..., POS] += _per_row(delta, x)[..., None, :]
            out.set(key, x)
    for key, mask_key in TOKEN_KEYS:
        if key in present:
            x = td[key].clone()
            pos = x[..., TOKEN_POSITION]
            shift = _per_row(delta, pos)
            if mask_key in present and td[mask_key].shape == pos.shape[:-1]:
                shift = shift * td[mask_key].to(x.dtype)[..., None]  # padding tokens stay where they are
            x[..., TOKEN_POSITION] = pos + shift
            out.set(key, x)
    for key in POINT_KEYS:
        if key in present:
            out.set(key, td[key] + _per_row(delta, td[key]))
    return out


def encoder_window(td: TensorDictBase, history: int | None = None) -> TensorDictBase:
    """The keys of windows ``td [M]`` that the policy encoder reads (``ENCODER_KEYS``, where present), with the
    ``hist_*`` keys cut to their last ``history`` frames (the encoder's ``policy_history``; None: all):
    what the reference bank keeps to re-encode ``h~_t`` per failed state."""
    out = td.select(*(k for k in ENCODER_KEYS if k in td.keys()))
    if history is not None:
        for key in (keys.HIST_WRIST, keys.HIST_TOKENS, keys.HIST_TOKEN_MASK):
            if key in out.keys():
                out.set(key, out[key][:, -history:].clone())
    return out


__all__ = ["ENCODER_KEYS", "REFERENCE_FRAMES", "check_reference_frame", "encoder_window", "frame_delta",
           "object_delta", "reference_delta", "translate_window"]
