"""The experience store of the self-improvement loop: D_succ, D_fail and D_repair (paper "Iterative
Self-Improvement Loop"; docs/improvement.md).

Three TorchRL ``TensorDictReplayBuffer``s on ``LazyMemmapStorage``:

- ``success`` / ``fail`` hold **frames**: the per-frame fields of the episode format (``data/episode.py``)
  plus ``episode`` (a store-wide episode id), ``step_count`` and ``success``; episodes are appended whole
  and never overwritten, so an episode is a contiguous slice of its split. A ``SliceSampler(traj_key=
  "episode")`` samples sub-trajectories; ``episodes(split)`` rebuilds whole episodes for ``EpisodeWindows``.
- ``repair`` holds DGAC's relabeled **windows** ``[B]`` (``REPAIR_KEYS`` at least); it is rebuilt every
  iteration (``clear_repairs``).

Layout under ``root``::

    store.json              commit point: fingerprint, counts, episode metadata, current snapshots
    snapshots/<split>.<gen> buffer.dumps() of a split (only the filled slots), one per split
    scratch/<split>/        the live memory-mapped storage (rebuilt from the snapshot on open)
    .lock                   held (flock) while a store object is open

Every change is saved by dumping the changed splits to ``snapshots/.tmp_*``, renaming them to a new
generation, then atomically replacing ``store.json``; a run killed at any point reopens at the last
committed ``store.json`` with every episode added before it. Leftover temporary or unreferenced snapshot
directories are removed on open. (This protects against a killed process, not a power loss: memory-mapped
data is not fsync'ed.)
"""

from __future__ import annotations

import fcntl
import json
import os
import re
import shutil
import uuid
from pathlib import Path

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyMemmapStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import RandomSampler, SliceSampler
from torchrl.data.replay_buffers.checkpointers import TensorStorageCheckpointer

from dgacrl import keys
from dgacrl.data.episode import (
    SCHEMA,
    EpisodeFormatError,
    check_memmap_files,
    validate_tensordict,
)
from dgacrl.data.windows import EpisodeWindows, WindowConfig

SUCCESS, FAIL, REPAIR = "success", "fail", "repair"
SPLITS = (SUCCESS, FAIL, REPAIR)
SPLIT_ID = {SUCCESS: 0, FAIL: 1, REPAIR: 2}  # values of keys.SPLIT
STORE_FILE = "store.json"
FORMAT_NAME, FORMAT_VERSION = "dgacrl-experience", 1
#: Per-frame bookkeeping added to every stored frame.
FRAME_KEYS = (keys.EPISODE, keys.STEP, keys.SUCCESS)
#: Keys every repaired window must carry (DGAC's relabeled chunk and its diagnostics, dgacrl/keys.py).
REPAIR_KEYS = (keys.EPISODE, keys.STEP, keys.ACTION_CHUNK, keys.REPAIRED, keys.ORIGINAL_ACTION, keys.RECOVERABLE,
               keys.RETRIEVED_INDEX, keys.SIMILARITY, keys.VALUE_GAP, keys.PRED_VALUE, keys.VALUE_GAIN)
_RECORD_KEYS = ("store_split", "store_start")  # bookkeeping of an episode record, not part of its metadata
_SNAPSHOT = re.compile(rf"^({'|'.join(SPLITS)})\.\d{{6}}$")


class ExperienceStoreError(RuntimeError):
    """A missing, corrupt, full or misused experience store; the message names the store and the file."""


class FingerprintMismatch(ExperienceStoreError):
    """The store on disk was written by another configuration."""


class _FilledSlotsCheckpointer(TensorStorageCheckpointer):
    """``storage.dumps/loads`` of the filled slots ``[:len]`` only (the stock checkpointer copies all
    ``capacity`` slots, ~100 MB for 50k frames, on every save). Valid because the store never wraps."""

    def dumps(self, storage, path) -> None:
        path = Path(path)
        path.mkdir(exist_ok=True)
        n = len(storage)
        if n:
            storage._storage[:n].memmap(str(path), copy_existing=True, num_threads=0)
        self._write_metadata(path, {}, is_pytree=False, length=n)

    def loads(self, storage, path) -> None:
        path = Path(path)
        with open(path / "storage_metadata.json") as f:
            n = json.load(f)["len"]
        if n:
            data = TensorDict.load_memmap(str(path))
            if not storage.initialized:
                storage._init(data[0])
            storage._storage[:n] = data
        storage._len = n


def _json_ready(obj, what: str):
    """A JSON round trip (tuples -> lists); raises a clear error for what JSON cannot hold."""
    try:
        return json.loads(json.dumps(obj))
    except (TypeError, ValueError) as err:
        raise ExperienceStoreError(f"{what} must be JSON-serializable ({err}).") from None


def write_json_atomic(path: Path, obj) -> None:
    """``obj`` as JSON into ``path`` through a unique temporary file, fsynced, then ``os.replace``: a crash leaves
    the old file (the store's, and every run file's: ``improve/run_files``)."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "w") as f:
            json.dump(obj, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def fingerprint_diff(stored: dict, given: dict) -> list[str]:
    """``["task=box vs sweep", ...]`` for every entry that differs (``<missing>`` on one side)."""
    out = []
    for k in sorted(set(stored) | set(given)):
        a, b = stored.get(k, "<missing>"), given.get(k, "<missing>")
        if a != b:
            out.append(f"{k}={a} vs {b}")
    return out


def store_episode_ids(dataset: EpisodeWindows) -> torch.Tensor:
    """``[num_episodes]`` store episode ids of a dataset built from ``ExperienceStore.episodes`` (the
    ``episode`` entry of each meta); ``EpisodeWindows`` itself numbers its episodes 0..n-1."""
    return torch.tensor([int(m.get(keys.EPISODE, i)) for i, m in enumerate(dataset.metas)], dtype=torch.long)


def window_index(dataset: EpisodeWindows, episode: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """``episode [B]`` (store ids), ``step [B]`` -> ``[B]`` global frame indices of ``dataset``; raises if a
    pair is not in it."""
    episode, step = torch.as_tensor(episode).long().reshape(-1), torch.as_tensor(step).long().reshape(-1)
    ids = store_episode_ids(dataset)
    order = torch.argsort(ids)
    pos = torch.searchsorted(ids[order], episode).clamp(max=len(ids) - 1)
    local = order[pos]
    found = ids[local] == episode
    if not bool(found.all()):
        missing = sorted(set(episode[~found].tolist()))[:5]
        raise ExperienceStoreError(f"episodes {missing} are not in the window dataset (store ids "
                                   f"{ids.tolist()[:10]}...); build it from the same store split.")
    length = dataset.ep_len[local]
    bad = (step < 0) | (step >= length)
    if bool(bad.any()):
        i = int(bad.nonzero()[0])
        raise ExperienceStoreError(f"step_count={int(step[i])} is outside episode {int(episode[i])} "
                                   f"(length {int(length[i])}).")
    return dataset.ep_start[local] + step


def relabeled_windows(dataset: EpisodeWindows, repairs: TensorDictBase) -> TensorDict:
    """D_repair as training windows ``[B]``: the failed windows of ``repairs`` (``episode``, ``step_count``)
    gathered from ``dataset`` (D_fail), with ``action_chunk`` replaced by DGAC's chunk where ``repaired``
    (a sampled chunk is valid over all H steps: ``action_mask`` True) and the repair keys attached."""
    g = window_index(dataset, repairs[keys.EPISODE], repairs[keys.STEP])
    td = dataset.__getitems__(g)
    rep = repairs[keys.REPAIRED].to(torch.bool)
    td[keys.ACTION_CHUNK] = torch.where(rep[:, None, None], repairs[keys.ACTION_CHUNK].to(td[keys.ACTION_CHUNK]),
                                        td[keys.ACTION_CHUNK])
    td[keys.ACTION_MASK] = td[keys.ACTION_MASK] | rep[:, None]
    td[keys.EPISODE] = repairs[keys.EPISODE].long()
    for k in REPAIR_KEYS:
        if k not in (keys.EPISODE, keys.STEP, keys.ACTION_CHUNK):
            td[k] = repairs[k]
    return td


def repair_labels(dataset: EpisodeWindows, repairs: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
    """D_repair as per-window labels of ``dataset`` (built from the same store): ``action_chunk [N, H, 20]``
    (DGAC's chunk at the repaired windows, zeros elsewhere) and ``relabeled [N]`` (True where a window was
    repaired), the inputs of ``LabeledWindows``."""
    n, H = len(dataset), dataset.cfg.chunk
    chunk, relabeled = torch.zeros(n, H, 20), torch.zeros(n, dtype=torch.bool)
    if repairs.batch_size[0]:
        rep = repairs[keys.REPAIRED].to(torch.bool)
        g = window_index(dataset, repairs[keys.EPISODE][rep], repairs[keys.STEP][rep])
        chunk[g] = repairs[keys.ACTION_CHUNK][rep].float()
        relabeled[g] = True
    return chunk, relabeled


class ExperienceStore:
    """D_succ / D_fail / D_repair on persistent memory-mapped TorchRL buffers (module docstring).

    Args:
        root: directory of the store (created; must not hold a store already: use ``open``).
        fingerprint: JSON-able dict of what makes stored data comparable (task, robot, H, H', token
            sizes, ...); ``open`` refuses a store written with another one.
        capacity: frames per split (success, fail) and windows of the repair buffer; an int or a dict
            per split. Adding past it raises (the store never overwrites collected data).
        slice_len: length of the sub-trajectories ``sample_slices`` returns.
        optional_fields: optional episode fields to keep (e.g. ``("rgb",)``); by default only the
            required ones of ``data/episode.py`` SCHEMA are stored.
    """

    def __init__(self, root, fingerprint: dict, capacity: int | dict = 50_000, slice_len: int = 8,
                 optional_fields: tuple[str, ...] = ()):
        root = Path(root)
        if (root / STORE_FILE).exists():
            raise ExperienceStoreError(f"An experience store already exists at {root}: reopen it with "
                                       "ExperienceStore.open(root, fingerprint) or choose another directory.")
        unknown = [f for f in optional_fields if f not in SCHEMA or SCHEMA[f].required]
        if unknown:
            raise ValueError(f"optional_fields {unknown} are not optional episode fields; choose from "
                             f"{[k for k, s in SCHEMA.items() if not s.required]}.")
        state = {
            "format": FORMAT_NAME, "version": FORMAT_VERSION,
            "fingerprint": _json_ready(fingerprint, "fingerprint"),
            "capacity": self._capacities(capacity), "slice_len": int(slice_len),
            "fields": [k for k, s in SCHEMA.items() if s.required] + list(optional_fields),
            "dims": None, "next_episode": 0, "generation": 0, "repair_keys": None,
            "snapshots": dict.fromkeys(SPLITS), "episodes": [],
        }
        root.mkdir(parents=True, exist_ok=True)
        self._setup(root, state)
        self.save()

    # --- opening -------------------------------------------------------------------------------------
    @classmethod
    def open(cls, root, fingerprint: dict, create: bool = False, capacity: int | dict | None = None,
             slice_len: int | None = None, **kwargs) -> ExperienceStore:
        """Reopen the store at ``root`` (with everything committed before a crash). Raises
        ``FingerprintMismatch`` if it was written by another configuration, ``ExperienceStoreError`` naming
        the file if it is corrupt, ``FileNotFoundError`` if there is none (unless ``create``: then a new
        store is made with ``capacity``, ``slice_len`` and ``kwargs``)."""
        root = Path(root)
        path = root / STORE_FILE
        if not path.is_file():
            if create:
                extra = {k: v for k, v in (("capacity", capacity), ("slice_len", slice_len)) if v is not None}
                return cls(root, fingerprint, **extra, **kwargs)
            raise FileNotFoundError(f"No experience store at {root} (missing {STORE_FILE}); create one with "
                                    "ExperienceStore(root, fingerprint) or open(..., create=True).")
        try:
            state = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise ExperienceStoreError(f"{path}: cannot read the store index ({type(err).__name__}: {err}); "
                                       "the store is corrupt.") from None
        needed = ("format", "version", "fingerprint", "capacity", "slice_len", "fields", "dims", "next_episode",
                  "generation", "repair_keys", "snapshots", "episodes")
        if not isinstance(state, dict) or any(k not in state for k in needed):
            raise ExperienceStoreError(f"{path}: not an experience-store index (expected entries {needed}).")
        if state["format"] != FORMAT_NAME or state["version"] != FORMAT_VERSION:
            raise ExperienceStoreError(f"{path}: format {state['format']!r} v{state['version']} is not "
                                       f"{FORMAT_NAME!r} v{FORMAT_VERSION}.")
        diff = fingerprint_diff(state["fingerprint"], _json_ready(fingerprint, "fingerprint"))
        if diff:
            raise FingerprintMismatch(f"store at {root} was written by another configuration ({', '.join(diff)}): "
                                      "use a new out= directory or the same config.")
        if capacity is not None:
            state["capacity"] = cls._capacities(capacity)
        if slice_len is not None:
            state["slice_len"] = int(slice_len)
        store = cls.__new__(cls)
        store._setup(root, state)
        try:
            store._load_snapshots()
        except BaseException:
            store.close()
            raise
        return store

    @staticmethod
    def _capacities(capacity: int | dict) -> dict:
        cap = dict.fromkeys(SPLITS, capacity) if isinstance(capacity, int) else {**capacity}
        if set(cap) != set(SPLITS) or any(not isinstance(v, int) or v < 1 for v in cap.values()):
            raise ValueError(f"capacity must be a positive int or a dict with positive ints for {SPLITS}, "
                             f"got {capacity!r}.")
        return cap

    def _setup(self, root: Path, state: dict) -> None:
        self.root, self._state, self._dirty = root, state, set()
        self._lock = open(root / ".lock", "a")  # noqa: SIM115 - held until close()
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self._lock.close()
            self._lock = None
            raise ExperienceStoreError(f"The store at {root} is already open (in this or another process); "
                                       "close the other ExperienceStore first (store.close()).") from None
        self._collect_garbage()
        self._buffers = {s: self._make_buffer(s) for s in SPLITS}

    def _make_buffer(self, split: str) -> TensorDictReplayBuffer:
        scratch = self.root / "scratch" / split
        shutil.rmtree(scratch, ignore_errors=True)  # stale memmaps of a previous process
        storage = LazyMemmapStorage(self._state["capacity"][split], scratch_dir=scratch)
        sampler = (RandomSampler() if split == REPAIR
                   else SliceSampler(slice_len=self._state["slice_len"], traj_key=keys.EPISODE))
        return TensorDictReplayBuffer(storage=storage, sampler=sampler, checkpointer=_FilledSlotsCheckpointer())

    def _load_snapshots(self) -> None:
        counts = {SUCCESS: 0, FAIL: 0, REPAIR: self._state.get("counts", {}).get(REPAIR)}
        for rec in self._state["episodes"]:
            counts[rec["store_split"]] += rec["length"]
        for split in SPLITS:
            name = self._state["snapshots"][split]
            expected = counts.get(split)
            if name is None:
                if expected:
                    raise ExperienceStoreError(f"{self.root / STORE_FILE}: lists {expected} {split} frames but no "
                                               "snapshot; the store is corrupt.")
                continue
            path = self.root / "snapshots" / name
            cap = self._state["capacity"][split]
            if (expected or 0) > cap:
                raise ExperienceStoreError(f"{self.root}: D_{split} holds {expected} entries, more than capacity="
                                           f"{cap}; open it with capacity >= {expected}.")
            for f in (path / "buffer_metadata.json", path / "storage" / "storage_metadata.json",
                      path / "storage" / "meta.json"):
                if not f.is_file():
                    raise ExperienceStoreError(f"{f}: missing; the {split} snapshot of the store is corrupt.")
            try:
                for meta in (path / "storage").rglob("meta.json"):
                    check_memmap_files(meta.parent, where=str(meta.parent))
                self._buffers[split].loads(path)
            except EpisodeFormatError as err:
                raise ExperienceStoreError(f"{err} (the {split} snapshot of the store is corrupt).") from None
            except Exception as err:  # noqa: BLE001 - torchrl/tensordict raise many kinds on bad files
                raise ExperienceStoreError(f"{path}: cannot load the {split} snapshot "
                                           f"({type(err).__name__}: {err}).") from None
            n = len(self._buffers[split])
            if expected is not None and n != expected:
                raise ExperienceStoreError(f"{path}: holds {n} entries, {STORE_FILE} lists {expected}; corrupt.")

    def _collect_garbage(self) -> None:
        """Remove temporary and unreferenced snapshot directories (left by a crash mid-save)."""
        snaps = self.root / "snapshots"
        if not snaps.is_dir():
            return
        keep = {n for n in self._state["snapshots"].values() if n}
        for p in snaps.iterdir():
            if p.name not in keep and (p.name.startswith(".tmp_") or _SNAPSHOT.match(p.name)):
                shutil.rmtree(p, ignore_errors=True)
        for p in self.root.glob(f".{STORE_FILE}.*.tmp"):
            p.unlink(missing_ok=True)

    def close(self) -> None:
        """Release the store (its scratch memmaps are deleted; the committed snapshot stays)."""
        if getattr(self, "_lock", None) is None:
            return
        self._buffers = {}
        shutil.rmtree(self.root / "scratch", ignore_errors=True)
        self._lock.close()
        self._lock = None

    def __enter__(self) -> ExperienceStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _check_open(self) -> None:
        if getattr(self, "_lock", None) is None:
            raise ExperienceStoreError(f"The store at {self.root} is closed; reopen it with ExperienceStore.open.")

    # --- persistence ---------------------------------------------------------------------------------
    def save(self) -> None:
        """Commit the changed splits: dump to a temporary dir, rename, then replace ``store.json``."""
        self._check_open()
        snaps_dir = self.root / "snapshots"
        snaps_dir.mkdir(exist_ok=True)
        gen = self._state["generation"] + 1
        snapshots = dict(self._state["snapshots"])
        written = []
        try:
            for split in sorted(self._dirty):
                buf = self._buffers[split]
                if len(buf) == 0:
                    snapshots[split] = None
                    continue
                name = f"{split}.{gen:06d}"
                tmp = snaps_dir / f".tmp_{name}_{uuid.uuid4().hex[:8]}"
                written.append(tmp)
                buf.dumps(tmp)
                os.replace(tmp, snaps_dir / name)
                written.append(snaps_dir / name)
                snapshots[split] = name
            state = {**self._state, "generation": gen, "snapshots": snapshots, "counts": self.counts()}
            write_json_atomic(self.root / STORE_FILE, state)
        except BaseException:
            for p in written:
                shutil.rmtree(p, ignore_errors=True)
            raise
        self._state, self._dirty = state, set()
        self._collect_garbage()

    # --- episodes (D_succ, D_fail) -------------------------------------------------------------------
    @property
    def fingerprint(self) -> dict:
        return dict(self._state["fingerprint"])

    @property
    def fields(self) -> list[str]:
        """The per-frame episode fields the store keeps."""
        return list(self._state["fields"])

    def add_episode(self, td: TensorDictBase, meta: dict, save: bool = True) -> str:
        """Store one episode (``TensorDict [T]`` in the episode format + its meta); returns the split it went
        to (``meta["success"]``: "success" or "fail"). ``meta["source"]`` tags it ("demo",
        "rollout_iter1", "adaptation", ...); the store assigns ``meta["episode"]``, a store-wide id. With
        ``save`` (default) the store is committed to disk before returning."""
        self._check_open()
        where = f"episode (source={meta.get('source', '?')!r}) added to the store at {self.root}"
        dims = self._state["dims"]
        try:
            bound = validate_tensordict(td, meta, where=where, dims=dims)
        except EpisodeFormatError as err:
            raise ExperienceStoreError(str(err)) from None
        missing = [f for f in self._state["fields"] if f not in td.keys()]
        if missing:
            raise ExperienceStoreError(f"{where}: lacks the stored fields {missing} (the store keeps "
                                       f"{self._state['fields']}).")
        split = SUCCESS if meta["success"] else FAIL
        T, buf, cap = td.batch_size[0], self._buffers[split], self._state["capacity"][split]
        if len(buf) + T > cap:
            raise ExperienceStoreError(f"{where}: D_{split} would hold {len(buf) + T} frames, more than its "
                                       f"capacity={cap}; reopen the store with a larger capacity=.")
        eid = self._state["next_episode"]
        record = _json_ready({**meta, keys.EPISODE: eid, "store_split": split, "store_start": len(buf)},
                             f"{where}: its meta")
        frames = td.select(*self._state["fields"]).to_tensordict()
        frames[keys.EPISODE] = torch.full((T,), eid, dtype=torch.long)
        frames[keys.STEP] = torch.arange(T)
        frames[keys.SUCCESS] = torch.full((T,), bool(meta["success"]))
        buf.extend(frames)
        self._state = {**self._state, "next_episode": eid + 1, "episodes": self._state["episodes"] + [record],
                       "dims": dims or self._stored_dims(bound)}
        self._dirty.add(split)
        if save:
            self.save()
        return split

    def _stored_dims(self, bound: dict) -> dict:
        """The symbolic sizes (Lz, D, Lp, ...) of the stored fields, fixed by the first episode."""
        syms = {d for f in self._state["fields"] for d in SCHEMA[f].shape if isinstance(d, str) and d != "T"}
        return {k: v for k, v in bound.items() if k in syms}

    def records(self, split: str | None = None) -> list[dict]:
        """Metadata of the stored episodes (plus ``episode``, ``store_split``, ``store_start``: the id, the split and
        the first frame in its buffer), by id."""
        return [dict(r) for r in self._state["episodes"] if split is None or r["store_split"] == split]

    @property
    def dims(self) -> dict | None:
        """The symbolic sizes (Lz, D, Lp, ...) of the stored fields (None before the first episode)."""
        return None if self._state["dims"] is None else dict(self._state["dims"])

    def episode_slices(self, split: str, sources: str | tuple | list | None = None,
                       require: bool = False) -> list[tuple[int, int, dict]]:
        """Where the episodes of ``split`` ("success"/"fail") lie in its buffer, by id, optionally only those
        whose ``source`` is in ``sources``: ``[(first frame, length, meta with its store id "episode")]``.
        ``require``: raise if there are none."""
        self._check_open()
        if split not in (SUCCESS, FAIL):
            raise ValueError(f"episodes are stored in the 'success' and 'fail' splits, got split={split!r}.")
        sources = (sources,) if isinstance(sources, str) else sources
        recs = [r for r in self._state["episodes"]
                if r["store_split"] == split and (sources is None or r["source"] in sources)]
        if require and not recs:
            what = f" with source in {list(sources)}" if sources is not None else ""
            hint = " (add the demos first: source='demo')" if split == SUCCESS else ""
            raise ExperienceStoreError(f"D_{split} of the store at {self.root} has no episodes{what}{hint}.")
        return [(r["store_start"], r["length"], {k: v for k, v in r.items() if k not in _RECORD_KEYS}) for r in recs]

    def frames(self, split: str) -> TensorDictBase:
        """The frames of "success"/"fail" ``[num_frames]`` in place: a view of the buffer's memory-mapped
        storage, not a copy (``EpisodeWindows.from_store`` reads it). Read it, do not write it; it is valid
        while the store is open and no episode is removed."""
        self._check_open()
        if split not in (SUCCESS, FAIL):
            raise ValueError(f"frames are stored in the 'success' and 'fail' splits, got split={split!r}.")
        storage = self._buffers[split].storage
        if not len(storage):
            raise ExperienceStoreError(f"D_{split} of the store at {self.root} is empty.")
        return storage._storage[: len(storage)]

    def episodes(self, split: str, sources: str | tuple | list | None = None,
                 require: bool = False) -> list[tuple[TensorDict, dict]]:
        """Whole episodes of ``split`` ("success"/"fail"), optionally only those whose ``source`` is in
        ``sources``: ``[(TensorDict [T] of the stored fields, meta with its store id "episode")]``, copies in
        memory (``EpisodeWindows.from_store`` reads them in place). ``require``: raise if there are none."""
        slices = self.episode_slices(split, sources, require)
        storage = self._buffers[split].storage
        return [(storage[s: s + n].select(*self._state["fields"]).clone(), meta) for s, n, meta in slices]

    def windows(self, split: str, cfg: WindowConfig | None = None, vocab=None,
                sources: str | tuple | list | None = None) -> EpisodeWindows:
        """``EpisodeWindows`` over the episodes of ``split``, read in place (``EpisodeWindows.from_store``; raises
        if there are none). Pass the same ``vocab`` for every split so instruction ids agree."""
        return EpisodeWindows.from_store(self, (split,), cfg or WindowConfig(), vocab=vocab, sources=sources)

    def buffer(self, split: str) -> TensorDictReplayBuffer:
        """The TorchRL buffer of a split, for sampling (add data through the store, not the buffer)."""
        self._check_open()
        return self._buffers[split]

    def sample_slices(self, split: str, batch_size: int) -> TensorDict:
        """``batch_size // slice_len`` sub-trajectories of ``slice_len`` frames, flat ``[batch_size]``."""
        L = self._state["slice_len"]
        if batch_size % L:
            raise ValueError(f"batch_size={batch_size} must be a multiple of slice_len={L}.")
        if not self.num_frames(split):
            raise ExperienceStoreError(f"D_{split} of the store at {self.root} is empty; nothing to sample.")
        return self._buffers[split].sample(batch_size)

    def num_frames(self, split: str) -> int:
        """Frames in "success"/"fail", windows in "repair"."""
        self._check_open()
        return len(self._buffers[split])

    def counts(self) -> dict[str, int]:
        """``{"success": episodes, "fail": episodes, "repair": windows}``."""
        self._check_open()
        n = {SUCCESS: 0, FAIL: 0}
        for r in self._state["episodes"]:
            n[r["store_split"]] += 1
        return {**n, REPAIR: len(self._buffers[REPAIR])}

    def remove_episodes(self, sources: str | tuple | list | set, save: bool = True) -> int:
        """Remove every episode whose ``source`` is in ``sources`` (e.g. ``rollout_iter2``, ``rollout_iter3``: what
        ``dgacrl improve ... redo=iter2`` drops), with the repair windows of removed failed episodes; returns how
        many episodes went. The kept episodes keep their order and ids; the next id continues after the largest
        kept one, so episodes added again get the ids a store that never held the removed ones would give them.
        Committed like every change (``save``): a crash leaves the store as it was before or after, never between;
        an error while saving reloads the last committed store."""
        self._check_open()
        if self._dirty:
            raise ExperienceStoreError(f"the store at {self.root} has uncommitted changes ({sorted(self._dirty)}); "
                                       "save() them before removing episodes.")
        sources = {sources} if isinstance(sources, str) else set(sources)
        gone = [r for r in self._state["episodes"] if r.get("source") in sources]
        if not gone:
            return 0
        gone_ids = {r[keys.EPISODE] for r in gone}
        before = self._state
        kept_records, buffers = [], {}
        try:
            for split in (SUCCESS, FAIL):
                recs = [r for r in self._state["episodes"] if r["store_split"] == split]
                if not any(r[keys.EPISODE] in gone_ids for r in recs):
                    continue
                storage = self._buffers[split].storage
                parts = []
                for r in recs:
                    if r[keys.EPISODE] not in gone_ids:
                        parts.append(storage[r["store_start"]: r["store_start"] + r["length"]].clone())
                buffers[split] = torch.cat(parts) if parts else None  # in memory before the scratch is rebuilt
            repair_keep = None
            n_rep = len(self._buffers[REPAIR])
            if n_rep:
                rep = self._buffers[REPAIR].storage[:n_rep].clone()
                keep = ~torch.isin(rep[keys.EPISODE].long(), torch.tensor(sorted(gone_ids), dtype=torch.long))
                if not bool(keep.all()):
                    repair_keep = rep[keep]
            for r in self._state["episodes"]:
                if r[keys.EPISODE] in gone_ids:
                    continue
                kept_records.append(dict(r))
            for split in (SUCCESS, FAIL):  # the kept episodes' new first frames
                start = 0
                for r in kept_records:
                    if r["store_split"] == split:
                        if split in buffers:
                            r["store_start"] = start
                        start += r["length"]
            for split, frames in buffers.items():
                self._buffers[split] = self._make_buffer(split)
                if frames is not None:
                    self._buffers[split].extend(frames)
                self._dirty.add(split)
            state = {**self._state, "episodes": kept_records,
                     "next_episode": max((r[keys.EPISODE] for r in kept_records), default=-1) + 1}
            if repair_keep is not None:
                self._buffers[REPAIR] = self._make_buffer(REPAIR)
                if repair_keep.batch_size[0]:
                    self._buffers[REPAIR].extend(repair_keep)
                else:
                    state["repair_keys"] = None
                self._dirty.add(REPAIR)
            self._state = state
            if save:
                self.save()
        except BaseException:  # the object back to the committed store (before the change, or after it)
            committed = json.loads((self.root / STORE_FILE).read_text())
            self._state = before if committed["generation"] == before["generation"] else committed
            self._dirty = set()
            self._buffers = {s: self._make_buffer(s) for s in SPLITS}
            self._load_snapshots()
            raise
        return len(gone)

    # --- D_repair --------------------------------------------------------------------------------------
    def add_repairs(self, td: TensorDictBase, save: bool = True) -> None:
        """Append DGAC's windows ``[B]`` (``REPAIR_KEYS`` at least; ``episode`` = the store id of a failed
        episode, ``step_count`` a frame of it). All batches of an iteration must have the same keys."""
        self._check_open()
        if td.batch_dims != 1:
            raise ExperienceStoreError(f"repairs must be a TensorDict [B], got batch_size={tuple(td.batch_size)}.")
        missing = [k for k in REPAIR_KEYS if k not in td.keys()]
        if missing:
            raise ExperienceStoreError(f"repair windows lack {missing} (required: {list(REPAIR_KEYS)}).")
        length = {r[keys.EPISODE]: r["length"] for r in self._state["episodes"] if r["store_split"] == FAIL}
        ep, step = td[keys.EPISODE].long().tolist(), td[keys.STEP].long().tolist()
        bad = [(e, s) for e, s in zip(ep, step) if e not in length or not 0 <= s < length[e]]
        if bad:
            raise ExperienceStoreError(f"repair windows {bad[:5]} are not (episode, step_count) frames of failed "
                                       f"episodes of the store at {self.root} (failed ids: {sorted(length)[:10]}).")
        leaves = _json_ready(sorted(td.keys(True, True), key=json.dumps), "repair keys")
        known = self._state["repair_keys"]
        if known is not None and leaves != known:
            extra, lacking = [k for k in leaves if k not in known], [k for k in known if k not in leaves]
            raise ExperienceStoreError(f"repair windows have the extra keys {extra} and lack {lacking} compared with "
                                       "the stored ones; every batch of an iteration needs the same keys "
                                       "(clear_repairs() starts a new set).")
        buf, cap = self._buffers[REPAIR], self._state["capacity"][REPAIR]
        if len(buf) + td.batch_size[0] > cap:
            raise ExperienceStoreError(f"D_repair would hold {len(buf) + td.batch_size[0]} windows, more than its "
                                       f"capacity={cap}; reopen the store with a larger capacity=.")
        buf.extend(td.to_tensordict())
        self._state = {**self._state, "repair_keys": leaves}
        self._dirty.add(REPAIR)
        if save:
            self.save()

    def repairs(self) -> TensorDict:
        """All repair windows ``[N]`` (the keys they were added with)."""
        self._check_open()
        n, known = len(self._buffers[REPAIR]), self._state["repair_keys"]
        if not n:
            return TensorDict({}, batch_size=[0])
        sel = [tuple(k) if isinstance(k, list) else k for k in known]
        return self._buffers[REPAIR].storage[:n].select(*sel).clone()

    def clear_repairs(self, save: bool = True) -> None:
        """Empty D_repair (rebuilt every iteration; the next batch may have other keys)."""
        self._check_open()
        self._buffers[REPAIR] = self._make_buffer(REPAIR)
        self._state = {**self._state, "repair_keys": None}
        self._dirty.add(REPAIR)
        if save:
            self.save()

    def __repr__(self) -> str:
        return f"ExperienceStore({str(self.root)!r}, counts={self.counts() if self._buffers else 'closed'})"
