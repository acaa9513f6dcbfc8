"""``DGACTransform``: Dynamics-Guided Action Correction (paper Alg. 1) as a TorchRL ``Transform``.

For a batch ``[B]`` of failed windows (the window contract of ``dgacrl.keys`` / ``data.windows``) and a
reference bank ``D_succ`` set with ``set_reference``:

1. retrieve ``o~_t`` (value TopK, then the most similar state; ``retrieval.retrieve``);
2. keep the recoverable states (``|V(o~_t) - V(o_t)| <= delta_v``, ``sim >= delta_s``, same instruction);
3. sample ``N`` candidates by integrating the composed velocity of ``h_t`` and ``h~_t`` (Eq. comp_fm);
4. predict each candidate's future with ``f`` and score it with ``V`` (or with a ``scorer`` given to the
   transform: the simulator scorers of ``improve/sim_scorer.py``, analysis tools of simulation);
5. select one (``selection``: max = ours, random/median/min = V3/V4/V5; ``reference`` = V2 copies the
   reference's chunk; ``none`` = V1 repairs nothing) and relabel ``action_chunk`` where repaired.

Used in a ``TensorDictReplayBuffer(transform=...)`` it relabels what ``sample`` returns and leaves what
``extend`` stores untouched (``_inv_call`` is the identity); ``Compose`` works too. See docs/dgac.md.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn
from torchrl.envs.transforms import Transform

from dgacrl import keys
from dgacrl.config import DGACSchema as _S
from dgacrl.dgac import candidates as C
from dgacrl.dgac import frame as F
from dgacrl.dgac import retrieval as R
from dgacrl.dgac.selection import TRANSFORM_MODES, check_selection, get_selector
from dgacrl.models.policy import NUM_INDICATORS

EMPTY_BANK = "D_succ is empty: collect or load successful episodes before DGAC"
#: Window keys DGAC reads (policy ``hist_*`` keys too when ``policy_history > 1``).
IN_KEYS = (keys.TOKENS, keys.TOKEN_MASK, keys.POINTS, keys.POINT_VISIBLE, keys.WRIST, keys.ACTION_CHUNK)
#: Keys DGAC writes on every window it sees.
OUT_KEYS = (keys.ACTION_CHUNK, keys.ORIGINAL_ACTION, keys.REPAIRED, keys.RECOVERABLE, keys.RETRIEVED_INDEX,
            keys.SIMILARITY, keys.VALUE_GAP, keys.PRED_VALUE, keys.VALUE_GAIN)
FEATURES = "features"  # nested key of the bank: the similarity features of D_succ
WINDOW = "window"  # nested key of the bank (reference_frame "failed" / "object"): the raw encoder keys of D_succ
#: ``scorer(td [R], chunks [R, N, H, 20]) -> [R, N]``: replaces ``V(f(o, a))``; NaN for all of a state's
#: candidates = the state is not scored (it keeps its action, ``repaired`` False)
Scorer = Callable[[TensorDictBase, Tensor], Tensor]


def _int(name: str, value: object, low: int, hint: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise ValueError(f"DGACConfig.{name} must be an integer >= {low}, got {name}={value!r}; {hint}")


#: ``DGACConfig.candidate_source``: "composed" (Eq. comp_fm, the paper's) | "references" (the moved chunks of the
#: N most similar successful frames)
CANDIDATE_SOURCES = ("composed", "references")


def check_candidate_source(name: str) -> str:
    """``name`` if it is one of ``CANDIDATE_SOURCES``, else ``ValueError`` listing them."""
    if name not in CANDIDATE_SOURCES:
        raise ValueError(f"unknown DGAC candidate_source {name!r}; valid: {list(CANDIDATE_SOURCES)} (composed: Eq. "
                         "comp_fm, the paper's; references: the moved chunks of the N most similar successes)")
    return name


@dataclass(frozen=True)
class DGACConfig:
    """Settings of Alg. 1 (paper names). Values without a paper source are ours (docs/dgac.md).

    ``n_candidates`` N (paper 16); ``top_k`` k of the value stage; ``delta_v`` / ``delta_s`` the recoverability
    thresholds (``V`` lies in [-1, 1]; with ``"geometric"`` similarity ``sim >= delta_s`` means a scene distance
    ``d <= -sigma_s ln(delta_s)``, 6.0 cm at the defaults); ``w_low``, ``w_high`` the range of ``w_n``
    (paper U(0.1, 1)); ``indicator`` the I of both contexts ``h_t`` and ``h~_t``; ``policy_steps`` /
    ``dynamics_steps`` Euler steps inside DGAC (None: the model's ``flow_steps``; 5 / 1 keep the candidates
    within ~1.6 cm of 10-step ones and rank as well as 10 dynamics steps, docs/dgac.md); ``batch_size`` failed
    states per chunk (``batch_size * n_candidates`` rows per forward); ``bf16`` runs the networks under
    bfloat16 autocast; ``seed`` seeds the transform's generator. ``reference_frame``: ``"failed"`` encodes
    ``h~_t`` from the reference translated into the failed state's frame (its hand-0 wrist on the failed
    state's, ``frame.translate_window``), per failed state; ``"object"`` likewise with the object nearest the
    failed hand on the failed state's object (``frame.object_delta``); ``"absolute"`` from the reference as recorded,
    once at ``set_reference`` (docs/dgac.md, "Reference frame"). ``wrist_pose``: where V's wrist of a predicted
    state comes from (``candidates.predicted_wrist``: f's effector tokens, or the command's pose with f's closure).
    """

    # the settings ``dgacrl improve`` exposes take their defaults from its schema (one definition each)
    n_candidates: int = _S.n_candidates
    top_k: int = _S.top_k
    delta_v: float = _S.delta_v
    delta_s: float = _S.delta_s
    w_low: float = 0.1
    w_high: float = 1.0
    selection: str = "max"
    indicator: int = 1
    policy_steps: int | None = _S.policy_steps
    dynamics_steps: int | None = _S.dynamics_steps
    batch_size: int = _S.batch_size
    similarity: str = _S.similarity
    sigma_s: float = _S.sigma_s
    bf16: bool = _S.bf16
    seed: int = 0
    reference_frame: str = _S.reference_frame
    wrist_pose: str = _S.wrist_pose
    candidate_source: str = _S.candidate_source

    @classmethod
    def from_schema(cls, schema, **overrides) -> DGACConfig:
        """From a ``config.DGACSchema`` (a run's ``dgac.*``): every field the two share, then ``overrides``."""
        shared = {f.name for f in fields(cls)} & {f.name for f in fields(schema)}
        return cls(**{**{n: getattr(schema, n) for n in shared}, **overrides})

    def __post_init__(self) -> None:
        _int("n_candidates", self.n_candidates, 1, "it is N, the candidates per failed state (paper 16)")
        _int("top_k", self.top_k, 1, "it is k of the value TopK stage (Eq. retrieval), e.g. 8")
        _int("batch_size", self.batch_size, 1, "failed states per chunk, e.g. 32")
        for name in ("policy_steps", "dynamics_steps"):
            v = getattr(self, name)
            if v is not None:
                _int(name, v, 1, "Euler steps inside DGAC, or None for the model's flow_steps")
        if not self.delta_v >= 0:  # also rejects NaN
            raise ValueError(f"DGACConfig.delta_v must be >= 0 (a value gap; V lies in [-1, 1]), got "
                             f"{self.delta_v=}; use float('inf') to disable the value test.")
        if not 0.0 <= self.delta_s <= 1.0:
            raise ValueError(f"DGACConfig.delta_s must be in [0, 1] (similarities lie in [0, 1]), got "
                             f"{self.delta_s=}; use 0 to disable the similarity test.")
        if not 0.0 <= self.w_low <= self.w_high:
            raise ValueError(f"DGACConfig needs 0 <= w_low <= w_high (paper w_n ~ U(0.1, 1)), got "
                             f"{self.w_low=} and {self.w_high=}.")
        check_selection(self.selection)
        check_candidate_source(self.candidate_source)
        F.check_reference_frame(self.reference_frame)
        C.check_wrist_pose(self.wrist_pose)
        R.make_similarity(self.similarity, sigma_s=self.sigma_s)  # unknown name / bad sigma_s raise here
        if isinstance(self.indicator, bool) or self.indicator not in range(NUM_INDICATORS):
            raise ValueError(f"DGACConfig.indicator must be 0, 1 or 2 (null), got {self.indicator!r}; the paper "
                             "conditions both contexts on I = 1.")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"DGACConfig.seed must be an int, got {self.seed!r}")


@contextlib.contextmanager
def _eval(*modules: nn.Module) -> Iterator[None]:
    """Put ``modules`` in eval mode (no dropout) and restore their training flags afterwards."""
    flags = [m.training for m in modules]
    try:
        for m in modules:
            m.eval()
        yield
    finally:
        for m, f in zip(modules, flags, strict=True):
            m.train(f)


@torch.no_grad()
def build_reference_bank(
    policy: nn.Module,
    value: nn.Module,
    similarity: R.Similarity,
    succ: TensorDictBase,
    indicator: int,
    batch_size: int = 256,
    keep_actions: bool = False,
    keep_windows: bool = False,
) -> TensorDict:
    """What DGAC needs of ``D_succ`` windows ``[M]``: a TensorDict ``[M]`` with ``value`` V(o') ``[M]``,
    ``instruction_id`` ``[M]`` (if present), ``features`` (``similarity.features``), the reference policy
    contexts ``h~`` (``context [M, Lc, W]``, ``context_mask [M, Lc]``, encoded with ``indicator``) and, with
    ``keep_actions``, ``action_chunk [M, H, 20]`` (V2). With ``keep_windows`` the contexts are replaced by
    ``window``: the keys the policy encoder reads (``frame.encoder_window``, its last ``policy_history``
    frames), to encode ``h~`` per failed state in that state's frame."""
    parts = []
    history = getattr(getattr(policy, "cfg", None), "policy_history", None)
    for s in range(0, succ.batch_size[0], batch_size):
        td = succ[s : s + batch_size]
        part = TensorDict({}, batch_size=td.batch_size, device=td.device)
        if keep_windows:
            part[WINDOW] = F.encoder_window(td, history)
        else:
            part.update(policy.encode(td, indicator=indicator))
        part[keys.VALUE] = value(td).float()
        part[FEATURES] = similarity.features(td, value)
        if keys.INSTRUCTION_ID in td.keys():
            part[keys.INSTRUCTION_ID] = td[keys.INSTRUCTION_ID].long()
        if keep_actions:
            part[keys.ACTION_CHUNK] = td[keys.ACTION_CHUNK].float()
        parts.append(part)
    return torch.cat(parts, dim=0)


class DGACTransform(Transform):
    """Relabel failed windows ``[B]`` with DGAC's corrective action chunks (paper Alg. 1, docs/dgac.md).

    ``DGACTransform(policy, dynamics, value, cfg)``, then ``set_reference(succ_windows [M])``; ``forward(td)``
    returns ``td`` with ``action_chunk [B, H, 20]`` relabeled where ``repaired [B]`` and the diagnostics
    ``original_action_chunk``, ``recoverable``, ``retrieved_index`` (-1: none), ``similarity``, ``value_gap``,
    ``pred_value``, ``value_gain = pred_value - V(o_t)`` (NaN where not repaired). Every window is treated
    as a failed state. Runs under ``torch.no_grad`` with the models in eval mode; deterministic for a seed
    (noise is drawn state by state, so batching does not change results). ``stats()`` counts the work.
    ``scorer`` (default None: ``V(f(o, a))``, ``candidates.score_candidates``) replaces the candidates'
    scores; the candidates and the noise drawn stay the same, so only the selection's input changes.
    """

    def __init__(self, policy: nn.Module, dynamics: nn.Module, value: nn.Module, cfg: DGACConfig | None = None,
                 scorer: Scorer | None = None):
        super().__init__(in_keys=list(IN_KEYS), out_keys=list(OUT_KEYS))
        self.cfg = cfg = cfg or DGACConfig()
        self.policy, self.dynamics, self.value = policy, dynamics, value
        self.scorer = scorer
        self.similarity = R.make_similarity(cfg.similarity, sigma_s=cfg.sigma_s)
        self.mode = cfg.selection
        self.selector = None if cfg.selection in TRANSFORM_MODES else get_selector(cfg.selection)
        self.register_buffer("delta_v", torch.tensor(float(cfg.delta_v)))
        self.register_buffer("delta_s", torch.tensor(float(cfg.delta_s)))
        self._bank: TensorDict | None = None  # build_reference_bank(D_succ), moved to the data's device on use
        self.manual_seed(cfg.seed)
        self.reset_stats()

    # --- state -----------------------------------------------------------------------------------------
    def manual_seed(self, seed: int) -> None:
        """Restart the transform's generator (all DGAC noise is drawn from it, on CPU)."""
        self._generator = torch.Generator().manual_seed(int(seed))

    def reset_stats(self) -> None:
        self._counts = {"failed_states": 0, "recoverable": 0, "repaired": 0}
        self._seconds = 0.0

    def stats(self) -> dict:
        """``{"failed_states", "recoverable", "repaired", "seconds", "corrections_per_s"}`` since the last
        ``reset_stats``; ``corrections_per_s`` = failed states processed per second of ``forward``."""
        rate = self._counts["failed_states"] / self._seconds if self._seconds > 0 else 0.0
        return {**self._counts, "seconds": self._seconds, "corrections_per_s": rate}

    @property
    def bank_size(self) -> int:
        return 0 if self._bank is None else int(self._bank.batch_size[0])

    def set_reference(self, succ_windows: TensorDictBase) -> DGACTransform:
        """Set ``D_succ`` (windows ``[M]``): precompute ``V(o')``, the similarity features and the reference
        contexts ``h~`` once (``reference_frame="failed"``: keep the encoder's keys instead, ``h~`` is encoded per
        failed state; V2 and ``candidate_source="references"`` also keep the chunks); call again after the models
        change. An empty bank raises ``ValueError``."""
        if succ_windows is None or succ_windows.batch_size[0] == 0:
            raise ValueError(EMPTY_BANK)
        with _eval(self.policy, self.value), self._autocast():
            bank = build_reference_bank(self.policy, self.value, self.similarity, succ_windows, self.cfg.indicator,
                                        keep_actions=self.mode == "reference"
                                        or self.cfg.candidate_source == "references",
                                        keep_windows=self.cfg.reference_frame != "absolute")
        self._bank = bank
        return self

    def clone(self) -> DGACTransform:
        """A copy sharing the models and the reference bank, with a generator of its own (at this one's state)
        and counters of its own: drawing from or counting in one leaves the other as it was."""
        other = super().clone()
        other._generator = torch.Generator()
        other._generator.set_state(self._generator.get_state())
        other._counts = dict(self._counts)
        return other

    # --- TorchRL hooks ---------------------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Replay-buffer ``sample`` / offline use: ``tensordict [B]`` relabeled (see class docstring), as a new
        TensorDict (a shallow copy: the input keeps its keys and values)."""
        return self._call(tensordict.copy())

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Identity: a buffer's ``extend`` stores the original failed windows, never relabeled ones."""
        return tensordict

    def transform_observation_spec(self, observation_spec):
        """Unchanged: DGAC relabels stored windows, it adds nothing to an environment's observations."""
        return observation_spec

    @torch.no_grad()
    def _call(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._bank is None or self.bank_size == 0:
            raise RuntimeError(f"{EMPTY_BANK} (call set_reference(succ_windows) first).")
        missing = [k for k in IN_KEYS if k not in tensordict.keys()]
        if missing:
            raise KeyError(f"DGACTransform needs training windows (dgacrl.keys 'Training windows'); missing "
                           f"{missing}. It relabels replay-buffer samples of failed windows, not env steps.")
        if tensordict.batch_dims != 1:
            raise ValueError(f"DGACTransform expects a batch [B] of windows, got batch_size "
                             f"{tuple(tensordict.batch_size)}; reshape(-1) first.")
        t0 = time.perf_counter()
        B = tensordict.batch_size[0]
        with _eval(self.policy, self.dynamics, self.value):
            outs = [self._correct(tensordict[s : s + self.cfg.batch_size]) for s in range(0, B, self.cfg.batch_size)]
        for key in OUT_KEYS:
            tensordict.set(key, torch.cat([o[key] for o in outs]) if outs else self._empty(tensordict, key))
        self._seconds += time.perf_counter() - t0
        self._counts["failed_states"] += B
        self._counts["recoverable"] += int(tensordict[keys.RECOVERABLE].sum())
        self._counts["repaired"] += int(tensordict[keys.REPAIRED].sum())
        return tensordict

    # --- Alg. 1 on one chunk -----------------------------------------------------------------------------
    def _bank_on(self, device: torch.device) -> TensorDict:
        """The reference bank on ``device`` (moved there once and kept); raises if none was set."""
        if self._bank is None:
            raise RuntimeError(f"{EMPTY_BANK} (call set_reference(succ_windows) first).")
        if self._bank.device != device:
            self._bank = self._bank.to(device)
        return self._bank

    def _autocast(self):
        device = next(self.policy.parameters()).device
        return torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.cfg.bf16)

    def _correct(self, td: TensorDictBase) -> dict[str, Tensor]:
        cfg, bank = self.cfg, self._bank_on(td.device)
        original = td.get(keys.ORIGINAL_ACTION, td[keys.ACTION_CHUNK])  # idempotent on relabeled windows
        with self._autocast():
            v_t = self.value(td).float()  # V(o_t) [b]
            ret = R.retrieve(v_t, bank[keys.VALUE], self.similarity.features(td, self.value), bank[FEATURES],
                             self.similarity, cfg.top_k, td.get(keys.INSTRUCTION_ID, None),
                             bank.get(keys.INSTRUCTION_ID, None))
        rec = R.recoverable(ret.value_gap, ret.similarity, float(self.delta_v), float(self.delta_s), ret.valid)
        b = td.batch_size[0]
        out = {keys.ORIGINAL_ACTION: original, keys.RECOVERABLE: rec, keys.RETRIEVED_INDEX: ret.index,
               keys.SIMILARITY: ret.similarity, keys.VALUE_GAP: ret.value_gap}
        pred = torch.full((b,), float("nan"), device=v_t.device)
        repaired = torch.zeros(b, dtype=torch.bool, device=v_t.device)
        action = original
        rows = rec.nonzero().squeeze(-1)
        if self.mode != "none" and len(rows):
            a_star, v_star = self._repair(td[rows], ret.index[rows])
            scored = ~torch.isnan(v_star)  # a scorer's NaN: the state was not scored
            rows, a_star, v_star = rows[scored], a_star[scored], v_star[scored]
            action = original.clone()
            action[rows] = a_star.to(original.dtype)
            pred[rows], repaired[rows] = v_star, True
        out.update({keys.ACTION_CHUNK: action, keys.REPAIRED: repaired, keys.PRED_VALUE: pred,
                    keys.VALUE_GAIN: pred - v_t})
        return out

    @torch.no_grad()
    def candidates(self, td: TensorDictBase, ref: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Alg. 1 lines 3-5 for states ``td [R]`` with retrieved references ``ref [R]`` (bank rows):
        ``(chunks [R, N, H, 20], values [R, N], u [R])``, all ``N`` candidates (1 for ``reference``) with
        ``V(o^_{t+H-1})`` (or the ``scorer``'s scores) and the uniforms of random selection. ``_repair``
        selects from these; analysis tools (``tools/dgac_ground_truth.py``) read them all. Draws from the
        transform's generator."""
        cfg, dev = self.cfg, td.device
        bank = self._bank_on(dev)
        n = 1 if self.mode == "reference" else cfg.n_candidates
        p, f = self.policy, self.dynamics
        noise = C.draw_noise(self._generator, td.batch_size[0], n, (p.horizon, p.action_dim), (f.Lz, f.D),
                             (f.Lp, f.Hp), cfg.w_low, cfg.w_high).to(dev)
        with _eval(p, f, self.value):
            with self._autocast():
                if self.mode == "reference":  # V2: the reference's own chunk is the only candidate
                    chunks = self.reference_chunk(td, ref)[:, None]
                elif cfg.candidate_source == "references":  # one reference per candidate, the N most similar
                    chunks = self.similar_reference_chunks(td, n)
                else:
                    h_t = p.encode(td, indicator=cfg.indicator)
                    h_tilde = self.reference_context(td, ref)
                    chunks = C.sample_candidates(p, h_t, h_tilde, noise.w_n, noise.eps_a, cfg.policy_steps)
                if self.scorer is None:
                    values = C.score_candidates(f, self.value, td, chunks, noise.eps_z, noise.eps_p,
                                                cfg.dynamics_steps, cfg.wrist_pose)
            if self.scorer is not None:  # outside autocast: the scorer runs its models its own way
                values = self.scorer(td, chunks.float()).to(device=dev, dtype=torch.float32)
        return chunks.float(), values, noise.u

    def reference_context(self, td: TensorDictBase, ref: Tensor) -> TensorDictBase:
        """``h~_t [R]`` (``context``, ``context_mask``) of the references ``ref [R]`` (bank rows) of the failed
        states ``td [R]``: ``reference_frame="failed"`` encodes each reference translated by
        ``delta = p_0(s_t) - p_0(s~_t)`` (``frame.translate_window``), ``"object"`` by the delta of the object
        nearest the failed hand (``frame.object_delta``), ``"absolute"`` gathers the bank's."""
        bank = self._bank_on(td.device)
        if self.cfg.reference_frame == "absolute":
            return bank.select(keys.CONTEXT, keys.CONTEXT_MASK)[ref]
        return self.policy.encode(self.reference_window(td, ref), indicator=self.cfg.indicator)

    def reference_window(self, td: TensorDictBase, ref: Tensor) -> TensorDictBase:
        """The bank's encoder keys of ``ref [R]`` in the frame of the failed states ``td [R]``
        (``reference_frame`` "failed" or "object")."""
        win = self._bank_on(td.device)[WINDOW][ref]
        return F.translate_window(win, F.frame_delta(self.cfg.reference_frame, td, win))

    def reference_chunk(self, td: TensorDictBase, ref: Tensor) -> Tensor:
        """V2's correction: the references' ``action_chunk [R, H, 20]``, translated into the failed states'
        frame of ``reference_frame`` ("failed" or "object")."""
        bank = self._bank_on(td.device)
        chunk = bank[keys.ACTION_CHUNK][ref]
        if self.cfg.reference_frame == "absolute":
            return chunk
        delta = F.frame_delta(self.cfg.reference_frame, td, bank[WINDOW][ref])
        return F.translate_window(TensorDict({keys.ACTION_CHUNK: chunk}, batch_size=[len(ref)]), delta)[
            keys.ACTION_CHUNK]

    def similar_references(self, td: TensorDictBase, n: int) -> Tensor:
        """Bank rows ``[R, n]`` of the ``n`` frames most similar to each failed state of ``td [R]`` (the similarity
        alone, same instruction; a bank of fewer frames is repeated), most similar first."""
        bank = self._bank_on(td.device)
        m = self.bank_size
        q = self.similarity.features(td, self.value)
        sim = self.similarity.score(q, bank[FEATURES].unsqueeze(0).expand(td.batch_size[0], m))  # [R, M]
        group = td.get(keys.INSTRUCTION_ID, None)
        if group is not None and keys.INSTRUCTION_ID in bank.keys():
            sim = sim.masked_fill(group.view(-1, 1) != bank[keys.INSTRUCTION_ID].view(1, -1), -1.0)
        top = sim.topk(min(n, m), dim=1).indices  # [R, n']
        return top[:, torch.arange(n, device=top.device) % top.shape[1]]

    def similar_reference_chunks(self, td: TensorDictBase, n: int) -> Tensor:
        """``candidate_source="references"``: for failed states ``td [R]``, the ``action_chunk`` of their ``n``
        most similar bank frames (``similar_references``) moved into the state's ``reference_frame``
        (``reference_chunk``) -> ``[R, n, H, 20]``."""
        top = self.similar_references(td, n)
        return torch.stack([self.reference_chunk(td, top[:, j]) for j in range(n)], dim=1)

    def _repair(self, td: TensorDictBase, ref: Tensor) -> tuple[Tensor, Tensor]:
        """Recoverable states ``td [R]`` with references ``ref [R]`` -> ``(a* [R, H, 20], V(o^*) [R])``."""
        chunks, values, u = self.candidates(td, ref)
        pick = torch.zeros(len(ref), dtype=torch.long, device=td.device) if self.selector is None \
            else self.selector(values, u)
        rows = torch.arange(len(ref), device=td.device)
        return chunks[rows, pick], values[rows, pick]

    def _empty(self, td: TensorDictBase, key: str) -> Tensor:
        """Zero-length output of ``key`` for an empty batch."""
        like = {keys.ACTION_CHUNK: td[keys.ACTION_CHUNK], keys.ORIGINAL_ACTION: td[keys.ACTION_CHUNK]}
        if key in like:
            return like[key]
        dtype = {keys.REPAIRED: torch.bool, keys.RECOVERABLE: torch.bool, keys.RETRIEVED_INDEX: torch.long}
        return torch.zeros(0, dtype=dtype.get(key, torch.float32), device=td.device)

    def __repr__(self) -> str:
        c = self.cfg
        return (f"{type(self).__name__}(selection={c.selection!r}, N={c.n_candidates}, top_k={c.top_k}, "
                f"delta_v={c.delta_v}, delta_s={c.delta_s}, similarity={c.similarity!r}, "
                f"reference_frame={c.reference_frame!r}, bank={self.bank_size})")


__all__ = ["EMPTY_BANK", "DGACConfig", "DGACTransform", "Scorer", "build_reference_bank"]
