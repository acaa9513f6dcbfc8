"""Training windows cut from episodes: the batch contract of every model (``dgacrl.keys``).

For a frame t of an episode with frames 0..T (T = last frame) and history H', chunk H:

- history ``z_{t-H'+1:t}``, ``s_{t-H'+1:t}`` and ``P_t`` (tracks of frames t-H'+1..t) — frames before
  the start repeat frame 0 (the scene was static before recording, as in ``WorldStateObserver``);
- the action chunk ``a_{t:t+H-1}`` — past the end padded with the last action, ``action_mask`` False;
- the future state ``o_{t+H-1} = (z, P)`` at ``min(t+H-1, T)``;
- the value target ``V_t = γ^{T-t} r_T`` (paper, sparse terminal reward on the last frame);
- for the TD term: ``reward`` r_t, ``done`` (t = T) and ``next`` = the value inputs at t+1.

All episodes are concatenated once into flat tensors; a batch is gathered with index arithmetic
(``__getitems__``), so the DataLoader does no per-sample Python work. ``EpisodeWindows.from_store`` reads the
episodes of an ``ExperienceStore`` in place instead: the flat frames are the store's memory-mapped TorchRL
storages, and a batch gathers its rows from them (no second copy of D_succ / D_fail in memory).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torch.utils.data import Dataset

from dgacrl import keys
from dgacrl.data.episode import load_episode, validate_tensordict
from dgacrl.models.language import InstructionVocab

#: The per-frame episode fields windows are cut from.
WINDOW_FIELDS = (keys.TOKENS, keys.TOKEN_MASK, keys.TRACKS, keys.TRACK_VISIBLE, keys.WRIST, keys.ACTION, keys.REWARD)


@dataclass(frozen=True)
class WindowConfig:
    """Window sizes (paper: H' = 15, H = 30) and the value discount."""

    history: int = 15  # H'
    chunk: int = 10  # H
    gamma: float = 0.98
    indicator: int = 2  # I for every sample (2 = null: human videos carry no improvement label)

    def __post_init__(self) -> None:
        if self.history < 1 or self.chunk < 1:
            raise ValueError(f"Got history={self.history} and chunk={self.chunk}; both must be >= 1.")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma}.")
        if self.indicator not in (0, 1, 2):
            raise ValueError(f"indicator must be 0, 1 or 2 (null), got {self.indicator}.")


class EpisodeWindows(Dataset):
    """Every frame of every episode as a training window (see module docstring).

    ``episodes``: list of (TensorDict [T_i], meta) pairs or episode directories.
    ``vocab``: instruction vocabulary (default: the episodes' instructions in order of appearance); an
    episode whose instruction is not in it raises ``KeyError``.
    """

    def __init__(self, episodes: list, cfg: WindowConfig = WindowConfig(), vocab: InstructionVocab | None = None):
        if not episodes:
            raise ValueError("EpisodeWindows needs at least one episode.")
        loaded = [load_episode(e) if isinstance(e, (str, Path)) else e for e in episodes]
        dims = None
        for i, (td, meta) in enumerate(loaded):
            dims = validate_tensordict(td, meta, where=f"episode {i}", dims=dims and {
                k: v for k, v in dims.items() if k != "T"})
        self._index(cfg, vocab, [m for _, m in loaded], [td.batch_size[0] for td, _ in loaded], dims)
        self.frames = torch.cat([td.select(*WINDOW_FIELDS).to_tensordict() for td, _ in loaded], dim=0)

    @classmethod
    def from_store(cls, store, splits: tuple[str, ...] = ("success", "fail"), cfg: WindowConfig = WindowConfig(),
                   vocab: InstructionVocab | None = None, sources: str | tuple | list | None = None,
                   require: bool = True) -> EpisodeWindows:
        """The windows of the episodes of ``splits`` of an ``ExperienceStore`` (``data/experience.py``), read in
        place: the frames stay in the store's memory-mapped TorchRL storages and each batch gathers its rows
        from them. The same windows, in the same order (the splits as given, each split's episodes by id), as
        ``EpisodeWindows(store.episodes(split, sources) + ...)``, which copies every episode. ``sources``
        filters by ``meta["source"]``; ``require``: raise if the first split has none. Valid while the store is
        open and holds these episodes (adding episodes moves no stored frame; ``remove_episodes`` does)."""
        parts, rows, part_of, metas, lengths = [], [], [], [], []
        for i, split in enumerate(splits):
            slices = store.episode_slices(split, sources, require=require and i == 0)
            if not slices:
                continue
            view = store.frames(split)  # memory-mapped leaves, read as plain tensors (same memory, faster indexing)
            parts.append({k: view[k].as_subclass(torch.Tensor) for k in WINDOW_FIELDS})
            for start, length, meta in slices:
                rows.append(torch.arange(start, start + length))
                metas.append(meta)
                lengths.append(length)
            part_of.append(torch.full((sum(n for _, n, _ in slices),), len(parts) - 1, dtype=torch.long))
        if not metas:
            raise ValueError(f"EpisodeWindows.from_store: the splits {list(splits)} of {store.root} hold no "
                             f"episodes{'' if sources is None else f' with source in {sources}'}.")
        self = cls.__new__(cls)
        self._index(cfg, vocab, metas, lengths, store.dims)
        self._parts, self._row, self._part = parts, torch.cat(rows), torch.cat(part_of)
        return self

    def _index(self, cfg: WindowConfig, vocab: InstructionVocab | None, metas: list[dict], lengths: list[int],
               dims: dict | None) -> None:
        """The episode bookkeeping: global frame i of the dataset is frame ``frame_step[i]`` of episode
        ``frame_episode[i]``; episodes are laid out in order."""
        self.cfg, self.dims, self.metas = cfg, dims, list(metas)
        self.vocab = vocab if vocab is not None else InstructionVocab(dict.fromkeys(m["instruction"] for m in metas))
        self.ep_len = torch.tensor(lengths)
        self.ep_start = torch.cumsum(self.ep_len, 0) - self.ep_len
        self.ep_instruction = torch.tensor([self.vocab.id(m["instruction"]) for m in metas])
        self.ep_success = torch.tensor([bool(m["success"]) for m in metas])
        self.frame_episode = torch.repeat_interleave(torch.arange(len(lengths)), self.ep_len)
        #: [N] each window's step t within its episode
        self.frame_step = torch.arange(int(self.ep_len.sum())) - self.ep_start[self.frame_episode]

    @property
    def frames(self) -> TensorDict:
        """All frames ``[N]`` of ``WINDOW_FIELDS`` as one TensorDict. For a dataset read from a store this is a
        copy (``field`` reads one field, ``__getitems__`` a batch, without one)."""
        if self._row is None:
            return self._parts[0]
        return TensorDict({k: self.field(k) for k in WINDOW_FIELDS}, batch_size=[len(self)])

    @frames.setter
    def frames(self, frames: TensorDict) -> None:
        self._parts, self._row, self._part = [frames], None, None

    @property
    def in_place(self) -> bool:
        """True when the frames are read from a store's storage (``from_store``), not held in memory."""
        return self._row is not None

    def field(self, key: str, index=None) -> torch.Tensor:
        """One per-frame field at global frame indices ``index`` (any shape; None: every frame), ``[*index.shape,
        ...]``."""
        if self._row is None:  # in memory: the stored tensor itself for index=None
            return self._parts[0][key] if index is None else self._parts[0][key][torch.as_tensor(index, dtype=torch.long)]
        idx = torch.arange(len(self)) if index is None else torch.as_tensor(index, dtype=torch.long)
        if len(self._parts) == 1:
            return self._parts[0][key][self._row[idx]]
        part = self._part[idx]
        return self._take(key, idx, [(p, part == p) for p in range(len(self._parts))])

    def _take(self, key: str, idx: torch.Tensor, masks: list) -> torch.Tensor:
        """``key`` at global frame indices ``idx`` read from several splits' storages: ``masks`` ``[(split, mask over
        idx's leading dims)]`` say which split holds which entries."""
        first = self._parts[0][key]
        out = torch.empty((*idx.shape, *first.shape[1:]), dtype=first.dtype)
        for p, m in masks:
            out[m] = self._parts[p][key][self._row[idx[m]]]
        return out

    def __len__(self) -> int:
        return int(self.frame_episode.shape[0])

    @property
    def num_episodes(self) -> int:
        return len(self.ep_len)

    def __getitem__(self, index: int) -> TensorDict:
        return self.__getitems__([index])[0]

    def __getitems__(self, indices) -> TensorDict:
        """Gather a batch of windows ``[B]`` for global frame indices."""
        g = torch.as_tensor(indices, dtype=torch.long)
        if self._row is None or len(self._parts) == 1:
            return self._gather(g, self.field)
        # from several splits: every frame of a window lies in its episode's split, so one mask per split over
        # the batch serves every field the window reads
        part = self._part[g]
        masks = [(p, part == p) for p in part.unique().tolist()]
        return self._gather(g, lambda key, idx: self._take(key, idx, masks))

    def _gather(self, g: torch.Tensor, take) -> TensorDict:
        """The windows ``[B]`` at global frame indices ``g``; ``take(key, index)`` reads a field's frames."""
        H, Hp, gamma = self.cfg.chunk, self.cfg.history, self.cfg.gamma
        ep = self.frame_episode[g]
        s, T = self.ep_start[ep], self.ep_len[ep]
        last = s + T - 1  # global index of the last frame

        hist = (g[:, None] - Hp + 1 + torch.arange(Hp)).clamp(min=s[:, None])  # [B, H']
        chunk_raw = g[:, None] + torch.arange(H)
        chunk = torch.minimum(chunk_raw, last[:, None])  # [B, H]
        fut = torch.minimum(g + H - 1, last)
        fut_hist = (fut[:, None] - Hp + 1 + torch.arange(Hp)).clamp(min=s[:, None])
        nxt = torch.minimum(g + 1, last)
        nxt_hist = (nxt[:, None] - Hp + 1 + torch.arange(Hp)).clamp(min=s[:, None])

        def points(idx):  # [B, H'] frame indices -> P [B, Lp, H', 3], visible [B, Lp, H']
            return take(keys.TRACKS, idx).transpose(1, 2), take(keys.TRACK_VISIBLE, idx).transpose(1, 2)

        P, P_vis = points(hist)
        P_fut, _ = points(fut_hist)
        P_next, P_next_vis = points(nxt_hist)
        t_local = g - s
        r_T = take(keys.REWARD, last)
        B = len(g)
        td = TensorDict({
            keys.HIST_TOKENS: take(keys.TOKENS, hist),
            keys.HIST_TOKEN_MASK: take(keys.TOKEN_MASK, hist),
            keys.HIST_WRIST: take(keys.WRIST, hist),
            keys.TOKENS: take(keys.TOKENS, g),
            keys.TOKEN_MASK: take(keys.TOKEN_MASK, g),
            keys.POINTS: P,
            keys.POINT_VISIBLE: P_vis,
            keys.WRIST: take(keys.WRIST, g),
            keys.ACTION_CHUNK: take(keys.ACTION, chunk),
            keys.ACTION_MASK: chunk_raw <= last[:, None],
            keys.FUTURE_TOKENS: take(keys.TOKENS, fut),
            keys.FUTURE_POINTS: P_fut,
            keys.INSTRUCTION_ID: self.ep_instruction[ep],
            keys.INDICATOR: torch.full((B,), self.cfg.indicator, dtype=torch.long),
            keys.VALUE_TARGET: gamma ** (T - 1 - t_local).float() * r_T,
            keys.REWARD: take(keys.REWARD, g),
            keys.DONE: g == last,
            keys.EPISODE: ep,
            keys.STEP: t_local,
            keys.NEXT: TensorDict({
                keys.TOKENS: take(keys.TOKENS, nxt),
                keys.TOKEN_MASK: take(keys.TOKEN_MASK, nxt),
                keys.POINTS: P_next,
                keys.POINT_VISIBLE: P_next_vis,
                keys.WRIST: take(keys.WRIST, nxt),
                keys.INSTRUCTION_ID: self.ep_instruction[ep],
            }, batch_size=[B]),
        }, batch_size=[B])
        return td

    def episode_indices(self, episode: int) -> torch.Tensor:
        """Global frame indices of one episode."""
        s = int(self.ep_start[episode])
        return torch.arange(s, s + int(self.ep_len[episode]))

    def action_stats(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-dimension mean and std of the actions ``[20]`` (for normalizers)."""
        a = self.field(keys.ACTION)
        return a.mean(0), a.std(0)


class LiveHistory:
    """The model inputs of the current frame from a live observation stream (the deployment twin of
    ``EpisodeWindows``): keeps the last H' observations; ``context()`` returns a TensorDict ``[1]`` with
    the history, current-state and conditioning keys (no targets)."""

    def __init__(self, cfg: WindowConfig, instruction_id: int, indicator: int | None = None):
        self.cfg, self.instruction_id = cfg, instruction_id
        self.indicator = cfg.indicator if indicator is None else indicator
        self.frames: list[dict] = []

    def reset(self) -> None:
        self.frames = []

    def push(self, obs: dict) -> None:
        if not self.frames:  # static past before the first frame, as in training windows
            self.frames = [obs] * self.cfg.history
        self.frames = (self.frames + [obs])[-self.cfg.history:]

    def context(self) -> TensorDict:
        if not self.frames:
            raise RuntimeError("LiveHistory.context() before any observation was pushed.")
        cur = self.frames[-1]

        def stack(key, dtype):
            return torch.as_tensor(np.stack([f[key] for f in self.frames]), dtype=dtype)[None]

        P = torch.as_tensor(cur[keys.POINTS], dtype=torch.float32)
        Hp = self.cfg.history
        if P.shape[1] != Hp:
            raise ValueError(f"The env's point history H'={P.shape[1]} differs from the model's H'={Hp}; "
                             "build the env with obs={'history': H'} matching the model.")
        return TensorDict({
            keys.HIST_TOKENS: stack(keys.TOKENS, torch.float32),
            keys.HIST_TOKEN_MASK: stack(keys.TOKEN_MASK, torch.bool),
            keys.HIST_WRIST: stack(keys.WRIST, torch.float32),
            keys.TOKENS: torch.as_tensor(cur[keys.TOKENS], dtype=torch.float32)[None],
            keys.TOKEN_MASK: torch.as_tensor(cur[keys.TOKEN_MASK], dtype=torch.bool)[None],
            keys.POINTS: P[None],
            keys.POINT_VISIBLE: torch.as_tensor(cur[keys.POINT_VISIBLE], dtype=torch.bool)[None],
            keys.WRIST: torch.as_tensor(cur[keys.WRIST], dtype=torch.float32)[None],
            keys.INSTRUCTION_ID: torch.tensor([self.instruction_id]),
            keys.INDICATOR: torch.tensor([self.indicator]),
        }, batch_size=[1])


class LabeledWindows(Dataset):
    """A subset of ``EpisodeWindows`` with per-window labels for policy extraction.

    ``indices [N]`` global frame indices of ``base``; optional per-window ``indicator [N]`` (I),
    ``weight [N]`` (AWR) and relabeled ``action_chunk [N, H, 20]`` with a ``relabeled [N]`` mask (DGAC
    repairs) overwrite what ``base`` would return. ``sampling_weight [N]`` (optional, >= 0, not all 0): how often
    training draws each window (``WindowDataModule``; None: uniformly).
    """

    def __init__(self, base: EpisodeWindows, indices: torch.Tensor, indicator: torch.Tensor | None = None,
                 weight: torch.Tensor | None = None, action_chunk: torch.Tensor | None = None,
                 relabeled: torch.Tensor | None = None, sampling_weight: torch.Tensor | None = None):
        n = len(indices)
        if sampling_weight is not None and (bool((sampling_weight < 0).any()) or not float(sampling_weight.sum()) > 0):
            raise ValueError("sampling_weight must be >= 0 and not all 0.")
        self.sampling_weight = sampling_weight
        for name, value in (("indicator", indicator), ("weight", weight), ("relabeled", relabeled),
                            ("sampling_weight", sampling_weight)):
            if value is not None and len(value) != n:
                raise ValueError(f"{name} has {len(value)} entries for {n} windows.")
        if (action_chunk is None) != (relabeled is None):
            raise ValueError("Give action_chunk and relabeled together.")
        self.base, self.indices = base, torch.as_tensor(indices, dtype=torch.long)
        self.indicator, self.weight = indicator, weight
        self.action_chunk, self.relabeled = action_chunk, relabeled

    def __len__(self) -> int:
        return len(self.indices)

    def __getitem__(self, i: int) -> TensorDict:
        return self.__getitems__([i])[0]

    def __getitems__(self, idx) -> TensorDict:
        idx = torch.as_tensor(idx, dtype=torch.long)
        td = self.base.__getitems__(self.indices[idx])
        if self.indicator is not None:
            td[keys.INDICATOR] = self.indicator[idx].long()
        if self.weight is not None:
            td[keys.SAMPLE_WEIGHT] = self.weight[idx].float()
        if self.action_chunk is not None:
            rel = self.relabeled[idx]
            chunk = torch.where(rel[:, None, None], self.action_chunk[idx], td[keys.ACTION_CHUNK])
            td[keys.ACTION_CHUNK] = chunk
            td[keys.ACTION_MASK] = torch.where(rel[:, None], torch.ones_like(td[keys.ACTION_MASK]),
                                               td[keys.ACTION_MASK])
        return td
