"""``FrameWindows``: the training windows DGAC reads, built from a TorchRL replay buffer of collector frames.

A TorchRL user's buffer holds env steps (``tokens``, ``token_mask``, ``points``, ``point_visible``,
``wrist_state``, ``action``, ``is_init`` and ``("next", "done")``), as a ``Collector`` writes them. Sampled
with ``SliceSampler(end_key=("next", "done"), ...)``, a batch ``[N]`` is a run of contiguous slices of
episodes (each slice ends where ``("next", "truncated")`` or ``("next", "done")`` is set). ``FrameWindows``
turns every frame t of a slice whose window lies in it into the window of ``data/windows.py``:

- history ``hist_* [M, H', ...]`` of frames t-H'+1..t (before an episode's first frame, ``is_init``, the first
  frame repeats, as in ``EpisodeWindows``), ``points`` / ``point_visible`` the frame's own (the env's P_t);
- the action chunk ``action_chunk [M, H, 20]`` of t..t+H-1 (past the episode end, ``("next", "done")``, the
  last action repeats; ``action_mask`` False after the terminal frame's repeat, as in ``EpisodeWindows``);
- ``instruction_id`` and ``indicator`` (given, or read from the frames), ``step_count`` if present.

A frame whose history reaches before its slice's start (not an episode start), or whose chunk runs past its
slice's end (not an episode end), gives no window: the output has ``M <= N`` windows. So
``Compose(FrameWindows(H', H, ...), DGACTransform(...))`` relabels failed states sampled from a plain buffer.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.envs.transforms import Transform

from dgacrl import keys

#: what a frame must hold
FRAME_KEYS = (keys.TOKENS, keys.TOKEN_MASK, keys.POINTS, keys.POINT_VISIBLE, keys.WRIST, keys.ACTION, keys.IS_INIT)
#: what every window holds
WINDOW_KEYS = (keys.HIST_TOKENS, keys.HIST_TOKEN_MASK, keys.HIST_WRIST, keys.TOKENS, keys.TOKEN_MASK, keys.POINTS,
               keys.POINT_VISIBLE, keys.WRIST, keys.ACTION_CHUNK, keys.ACTION_MASK, keys.INSTRUCTION_ID,
               keys.INDICATOR)


class FrameWindows(Transform):
    """Collector frames ``[N]`` (contiguous slices, see module docstring) -> windows ``[M]`` (``data/windows.py``
    keys) with history H' = ``history``, chunk H = ``chunk``; ``instruction_id`` / ``indicator`` fill those keys
    when the frames do not carry them (None: required in the frames). A replay-buffer / offline transform:
    ``extend`` stores the frames unchanged (``_inv_call`` is the identity)."""

    def __init__(self, history: int, chunk: int, instruction_id: int | None = None, indicator: int = 1):
        super().__init__(in_keys=list(FRAME_KEYS), out_keys=list(WINDOW_KEYS))
        if history < 1 or chunk < 1:
            raise ValueError(f"Got history={history} and chunk={chunk}; both must be >= 1.")
        if indicator not in (0, 1, 2):
            raise ValueError(f"indicator must be 0, 1 or 2 (null), got {indicator}.")
        self.history, self.chunk, self.instruction_id, self.indicator = int(history), int(chunk), instruction_id, indicator

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict)

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        f = tensordict.reshape(-1)
        missing = [k for k in FRAME_KEYS if k not in f.keys()] + \
            [k for k in ((keys.NEXT, keys.DONE),) if k not in f.keys(True)]
        if missing:
            raise KeyError(f"FrameWindows builds windows from collector frames; missing {missing} (an env from "
                           "envs.make_torchrl_env writes them; InitTracker writes is_init).")
        N, Hp, H = f.batch_size[0], self.history, self.chunk
        done = f[keys.NEXT, keys.DONE].reshape(N).bool()
        trunc = f.get((keys.NEXT, keys.TRUNCATED), None)
        end = done | (trunc.reshape(N).bool() if trunc is not None else torch.zeros_like(done))
        end[-1] = True  # the batch ends a slice
        i = torch.arange(N)
        slice_id = torch.cat([torch.zeros(1, dtype=torch.long), end[:-1].long().cumsum(0)])
        first = torch.zeros(int(slice_id[-1]) + 1, dtype=torch.long).scatter_reduce(0, slice_id, i, "amin",
                                                                                   include_self=False)
        last = torch.zeros_like(first).scatter_reduce(0, slice_id, i, "amax", include_self=False)
        s, e = first[slice_id], last[slice_id]  # each frame's slice bounds
        starts_episode = f[keys.IS_INIT].reshape(N).bool()[s]
        ends_episode = done[e]
        keep = ((i - Hp + 1 >= s) | starts_episode) & ((i + H - 1 <= e) | ends_episode)
        g, s, e, ends_episode = i[keep], s[keep], e[keep], ends_episode[keep]
        hist = (g[:, None] - Hp + 1 + torch.arange(Hp)).clamp(min=s[:, None])  # [M, H']
        raw = g[:, None] + torch.arange(H)
        chunk = torch.minimum(raw, e[:, None])  # [M, H]
        M = len(g)
        out = TensorDict({
            keys.HIST_TOKENS: f[keys.TOKENS][hist],
            keys.HIST_TOKEN_MASK: f[keys.TOKEN_MASK][hist],
            keys.HIST_WRIST: f[keys.WRIST][hist],
            keys.TOKENS: f[keys.TOKENS][g],
            keys.TOKEN_MASK: f[keys.TOKEN_MASK][g],
            keys.POINTS: f[keys.POINTS][g],
            keys.POINT_VISIBLE: f[keys.POINT_VISIBLE][g],
            keys.WRIST: f[keys.WRIST][g],
            keys.ACTION_CHUNK: f[keys.ACTION][chunk].to(torch.float32),
            # as EpisodeWindows: the terminal frame's repeated action counts, the padding after it does not
            keys.ACTION_MASK: raw <= (e + ends_episode.long())[:, None],
            keys.INSTRUCTION_ID: self._constant(f, keys.INSTRUCTION_ID, self.instruction_id, g),
            keys.INDICATOR: self._constant(f, keys.INDICATOR, self.indicator, g),
        }, batch_size=[M])
        if keys.STEP in f.keys():
            out[keys.STEP] = f[keys.STEP].reshape(N)[g]
        return out

    @staticmethod
    def _constant(f: TensorDictBase, key: str, value: int | None, g: torch.Tensor) -> torch.Tensor:
        if key in f.keys():
            return f[key].reshape(-1)[g].long()
        if value is None:
            raise KeyError(f"the frames carry no {key!r}: give FrameWindows({key}=...).")
        return torch.full((len(g),), int(value), dtype=torch.long)

    def transform_observation_spec(self, observation_spec):
        return observation_spec


__all__ = ["FRAME_KEYS", "FrameWindows", "WINDOW_KEYS"]
