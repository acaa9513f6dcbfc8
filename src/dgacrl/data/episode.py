"""The on-disk episode format (docs/data_format.md), shared by simulated and real human/robot data.

An episode is a directory holding a memory-mapped TensorDict with batch size ``[T]`` (one entry per
frame) plus ``episode.json`` (non-tensor metadata). Point trajectories are stored as per-frame tracks
``[T, Lp, 3]`` (what a 3D tracker such as TAPIP3D outputs); the ``P_t`` windows of H' frames are cut at
load time. Episodes are written atomically (to a temporary directory, then renamed), so an interrupted
writer never leaves a half-written episode behind.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from dgacrl import keys
from dgacrl.geometry import ACTION_DIM
from dgacrl.world_state import EFFECTOR_FORMAT_NOTE

FORMAT_NAME = "dgacrl-episode"
FORMAT_VERSION = 2  # 2: the effector is in the world state (dgacrl.world_state)
META_FILE = "episode.json"
EPISODE_PREFIX = "episode_"


class EpisodeFormatError(ValueError):
    """A malformed, truncated or inconsistent episode; the message names the episode and the field."""


@dataclass(frozen=True)
class FieldSpec:
    """Shape (symbolic names are matched across fields and episodes; ints are exact) and dtype."""

    shape: tuple
    dtype: torch.dtype
    required: bool = True
    doc: str = ""


#: Per-frame fields. "T" frames, "Lz" tokens of width "D", "Lp" tracked points, images "h" x "w".
SCHEMA: dict[str, FieldSpec] = {
    keys.TOKENS: FieldSpec(("T", "Lz", "D"), torch.float32, doc="z_t semantic tokens (DINO or object tokens)"),
    keys.TOKEN_MASK: FieldSpec(("T", "Lz"), torch.bool, doc="True where a token is real"),
    keys.TRACKS: FieldSpec(("T", "Lp", 3), torch.float32, doc="3D point tracks, world frame (m)"),
    keys.TRACK_VISIBLE: FieldSpec(("T", "Lp"), torch.bool, doc="tracker visibility"),
    keys.WRIST: FieldSpec(("T", ACTION_DIM), torch.float32, doc="s_t two-hand wrist pose + closure"),
    keys.ACTION: FieldSpec(("T", ACTION_DIM), torch.float32, doc="a_t commanded wrist pose + closure"),
    keys.REWARD: FieldSpec(("T",), torch.float32, doc="sparse: r_T in {+1, -1} on the last frame, else 0"),
    keys.CAM_EXTRINSICS: FieldSpec(("T", 4, 4), torch.float32, doc="world-from-camera transform"),
    keys.RGB: FieldSpec(("T", "h", "w", 3), torch.uint8, required=False, doc="head-camera images"),
}
#: Required metadata entries of episode.json and their types.
META_SCHEMA: dict[str, type | tuple[type, ...]] = {
    "format": str, "version": int, "length": int, "success": bool, "instruction": str, "task": str,
    "embodiment": str, "source": str, "control_dt": float, "intrinsics": list,
}


def episode_dir(root: str | os.PathLike, index: int) -> Path:
    return Path(root) / f"{EPISODE_PREFIX}{index:06d}"


def make_meta(length: int, success: bool, instruction: str, task: str, embodiment: str, control_dt: float,
              intrinsics: np.ndarray, source: str = "sim", **extra) -> dict:
    """Episode metadata with the required fields (extra entries, e.g. ``seed``, are kept)."""
    return {"format": FORMAT_NAME, "version": FORMAT_VERSION, "length": int(length), "success": bool(success),
            "instruction": instruction, "task": task, "embodiment": embodiment, "source": source,
            "control_dt": float(control_dt), "intrinsics": np.asarray(intrinsics, float).tolist(), **extra}


def save_episode(root: str | os.PathLike, index: int, td: TensorDict, meta: dict) -> Path:
    """Validate and write episode ``index`` under ``root`` atomically; returns its directory.
    Refuses to overwrite an existing episode."""
    final = episode_dir(root, index)
    if final.exists():
        raise FileExistsError(f"{final} exists; episodes are never overwritten (choose another index).")
    validate_tensordict(td, meta, where=str(final))
    tmp = Path(root) / f".tmp_{final.name}_{uuid.uuid4().hex[:8]}"
    tmp.mkdir(parents=True)
    try:
        td.memmap(prefix=str(tmp / "data"), num_threads=0)
        with open(tmp / META_FILE, "w") as f:
            json.dump(meta, f, indent=1)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def load_episode(path: str | os.PathLike, validate: bool = True) -> tuple[TensorDict, dict]:
    """Load a memory-mapped episode (``TensorDict [T]``, metadata); validated unless told not to."""
    path = Path(path)
    meta_path, data_path = path / META_FILE, path / "data"
    if not meta_path.is_file():
        raise EpisodeFormatError(f"{path}: missing {META_FILE} (not an episode, or an interrupted write).")
    try:
        with open(meta_path) as f:
            meta = json.load(f)
    except json.JSONDecodeError as err:
        raise EpisodeFormatError(f"{path}: {META_FILE} is not valid JSON ({err}).") from None
    if not data_path.is_dir():
        raise EpisodeFormatError(f"{path}: missing the data/ directory of memory-mapped tensors.")
    check_memmap_files(data_path, where=str(path))
    try:
        td = TensorDict.load_memmap(str(data_path))
    except Exception as err:  # truncated/corrupt memmap files raise various errors
        raise EpisodeFormatError(f"{path}: cannot read data/ ({type(err).__name__}: {err}).") from None
    if validate:
        validate_tensordict(td, meta, where=str(path))
    return td, meta


def check_memmap_files(data_path: str | os.PathLike, where: str = "episode") -> None:
    """Check every field's ``data/<field>.memmap`` against the shape and dtype in ``data/meta.json``.
    Runs before ``TensorDict.load_memmap``, which would silently zero-pad a truncated file (and grow it
    on disk)."""
    data_path = Path(data_path)
    try:
        entries = json.loads((data_path / "meta.json").read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise EpisodeFormatError(f"{where}: cannot read data/meta.json ({type(err).__name__}: {err}).") from None
    for name, entry in entries.items():
        if not (isinstance(entry, dict) and "shape" in entry and "dtype" in entry):
            continue  # the TensorDict's own entries (batch shape, class, ...)
        dtype = getattr(torch, str(entry["dtype"]).removeprefix("torch."), None)
        if not isinstance(dtype, torch.dtype):
            raise EpisodeFormatError(f"{where}: field {name!r} has an unknown dtype {entry['dtype']!r}.")
        file = data_path / f"{name}.memmap"
        expected = int(np.prod(entry["shape"])) * torch.empty((), dtype=dtype).element_size()
        if not file.is_file():
            raise EpisodeFormatError(f"{where}: field {name!r} has no data file data/{file.name}.")
        size = file.stat().st_size
        if size != expected:
            raise EpisodeFormatError(f"{where}: field {name!r}: data/{file.name} has {size} bytes, expected "
                                     f"{expected} for shape {tuple(entry['shape'])} {dtype} (truncated?).")


def validate_tensordict(td: TensorDict, meta: dict, where: str = "episode",
                        dims: dict[str, int] | None = None) -> dict[str, int]:
    """Check fields, shapes, dtypes, finiteness and metadata; returns the symbolic sizes it bound.
    ``dims`` pre-binds sizes (e.g. from another episode of the same corpus) to check consistency."""
    dims = dict(dims or {})
    for name, typ in META_SCHEMA.items():
        if name not in meta:
            raise EpisodeFormatError(f"{where}: metadata lacks {name!r}.")
        if not isinstance(meta[name], typ) or (typ is int and isinstance(meta[name], bool)):
            if not (typ is float and isinstance(meta[name], int)):
                raise EpisodeFormatError(f"{where}: metadata {name!r} must be {typ}, got {meta[name]!r}.")
    if meta["format"] == FORMAT_NAME and meta["version"] == 1:
        raise EpisodeFormatError(f"{where}: episode format v1 {EFFECTOR_FORMAT_NOTE}; re-record it "
                                 "(`dgacrl record-human ...`, or re-run the stage that wrote it), or append the "
                                 "effector tokens and tracks to your own data with dgacrl.world_state.")
    if meta["format"] != FORMAT_NAME or meta["version"] != FORMAT_VERSION:
        raise EpisodeFormatError(f"{where}: format {meta['format']!r} v{meta['version']} is not "
                                 f"{FORMAT_NAME!r} v{FORMAT_VERSION}.")
    if np.asarray(meta["intrinsics"]).shape != (3, 3):
        raise EpisodeFormatError(f"{where}: metadata 'intrinsics' must be a 3x3 matrix.")
    dims.setdefault("T", int(meta["length"]))
    if dims["T"] < 2:
        raise EpisodeFormatError(f"{where}: an episode needs at least 2 frames, got length={dims['T']}.")
    for name, spec in SCHEMA.items():
        if name not in td.keys():
            if spec.required:
                raise EpisodeFormatError(f"{where}: missing field {name!r} ({spec.doc}).")
            continue
        value = td.get(name)
        if value.dtype != spec.dtype:
            raise EpisodeFormatError(f"{where}: field {name!r} has dtype {value.dtype}, expected {spec.dtype}.")
        if value.ndim != len(spec.shape):
            raise EpisodeFormatError(f"{where}: field {name!r} has shape {tuple(value.shape)}, expected "
                                     f"{spec.shape}.")
        for axis, (sym, size) in enumerate(zip(spec.shape, value.shape)):
            expected = sym if isinstance(sym, int) else dims.setdefault(sym, int(size))
            if size != expected:
                hint = " (truncated?)" if sym == "T" else ""
                raise EpisodeFormatError(f"{where}: field {name!r} has size {size} on axis {axis} ({sym}), "
                                         f"expected {expected}{hint}.")
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise EpisodeFormatError(f"{where}: field {name!r} contains NaN or inf.")
    return dims


def list_episodes(root: str | os.PathLike) -> list[Path]:
    """Episode directories under ``root``, sorted; raises if there are none."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"No dataset directory at {root}.")
    paths = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith(EPISODE_PREFIX))
    if not paths:
        raise FileNotFoundError(f"No episodes ({EPISODE_PREFIX}NNNNNN/) under {root}: record some there first (e.g. "
                                f"`dgacrl record-human out={root}`) or point data= at a directory of episodes.")
    return paths


def split_episodes(paths: list[Path], val_fraction: float = 0.1, seed: int = 0) -> tuple[list[Path], list[Path]]:
    """Train/val split *by episode* (deterministic for a seed); at least one episode in each split
    when there are two or more."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction=}")
    order = np.random.default_rng(seed).permutation(len(paths))
    n_val = int(round(val_fraction * len(paths)))
    if val_fraction > 0 and len(paths) >= 2:
        n_val = min(max(n_val, 1), len(paths) - 1)
    val = sorted(paths[i] for i in order[:n_val])
    train = sorted(paths[i] for i in order[n_val:])
    return train, val


def episode_from_steps(frames: list[dict], actions: list[np.ndarray], rewards: list[float],
                       extrinsics: np.ndarray) -> TensorDict:
    """Assemble an episode TensorDict from per-frame observation dicts (the env's keys) and actions.

    ``frames[t]`` is the observation at t (T frames), ``actions[t]`` the action taken at t (the last
    frame repeats the previous action), ``rewards[t]`` the reward on arriving at frame t (so
    ``rewards[0] = 0`` and the sparse r_T sits on the last frame).
    """
    T = len(frames)
    if not (len(actions) == len(rewards) == T):
        raise ValueError(f"Got {T} frames, {len(actions)} actions and {len(rewards)} rewards; they must match.")
    fields = {k: torch.as_tensor(np.stack([f[k] for f in frames])) for k in frames[0]
              if k in (keys.TOKENS, keys.TOKEN_MASK, keys.POINTS, keys.POINT_VISIBLE, keys.WRIST, keys.RGB)}
    td = TensorDict({**fields, keys.ACTION: torch.as_tensor(np.stack(actions)),
                     keys.REWARD: torch.as_tensor(np.asarray(rewards))}, batch_size=[T])
    return episode_from_frames(td, extrinsics)


def episode_from_frames(frames: TensorDict, extrinsics: np.ndarray) -> TensorDict:
    """The episode TensorDict ``[T]`` (``SCHEMA``) from frames ``[T]`` with the env's observation keys
    (``points [T, Lp, H', 3]``, ...), ``action [T, 20]`` and ``reward [T]`` in the frame convention of
    ``episode_from_steps`` (e.g. a collected episode, ``eval/collect.py``): tracks are each frame's newest
    point positions, the camera extrinsics ``[4, 4]`` are repeated on every frame."""
    T = frames.batch_size[0]
    td = TensorDict({
        keys.TOKENS: frames[keys.TOKENS].to(torch.float32),
        keys.TOKEN_MASK: frames[keys.TOKEN_MASK].to(torch.bool),
        keys.TRACKS: frames[keys.POINTS][:, :, -1].to(torch.float32),
        keys.TRACK_VISIBLE: frames[keys.POINT_VISIBLE][:, :, -1].to(torch.bool),
        keys.WRIST: frames[keys.WRIST].to(torch.float32),
        keys.ACTION: frames[keys.ACTION].to(torch.float32),
        keys.REWARD: frames[keys.REWARD].to(torch.float32),
        keys.CAM_EXTRINSICS: torch.as_tensor(np.broadcast_to(extrinsics, (T, 4, 4)).copy(), dtype=torch.float32),
    }, batch_size=[T])
    if keys.RGB in frames.keys():
        td[keys.RGB] = frames[keys.RGB].to(torch.uint8)
    return td
