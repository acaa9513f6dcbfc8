"""Counterfactual probe: can DGAC's selection ``V(f(o, a))`` rank the action chunks of one state?

On a real robot one cannot return to a state and try several chunks from it; in MuJoCo one can
(``ManipulationEnv.snapshot`` / ``restore``). The probe

1. rolls a policy out on held-out seeds (the loop's policy, or the scripted human of the human videos) and
   snapshots the simulator and the policy at a few states per episode (``Episode``);
2. gives every state ``K`` alternative chunks (``probe_chunks``): the chunk the policy played there
   (``executed``), perturbations of it (``offset``: the wrist positions shifted by a few cm, ramped in over
   the chunk; ``closure``: the closures flipped) and, where DGAC retrieves a reference, DGAC's composed
   candidates (``dgac``, ``DGACTransform.candidates``);
3. executes each from the restored state (``execute_chunk``), then lets the policy continue to the end of
   the episode with the same noise for every candidate (common random numbers);
4. scores each chunk exactly as DGAC does (``dgac.candidates.score_candidates``, the run's
   ``dynamics_steps``, DGAC's noise drawing ``draw_noise``) and compares, within each state, with what
   really happened: f's endpoint error against copying the last frame and against f given another
   candidate of the same state, the rank correlation of predicted and true displacements (object and
   effector points), and the pair accuracy of ``V(f(o, a))`` and of ``V(real reached state)`` against the
   success after continuation (``pair_accuracy``).

The "real reached state" and f's target are both the window at ``t`` of the episode the candidate really
produced (``data.windows.EpisodeWindows``: ``future_points`` / ``future_tokens`` at ``min(t+H-1, T)``), so
the probe follows whatever the windows define as f's target. ``run_probe`` does the work for any
``ProbeSetup``; ``setup_from_run`` / ``setup_from_bundle`` build one, ``probe_summary`` is the cheap call for
the pipeline. Docs: docs/dgac.md ("Counterfactual probe").
"""

from __future__ import annotations

import copy
import json
import logging
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import NamedTuple, Protocol

import numpy as np
import torch
from scipy.stats import rankdata
from tensordict import TensorDictBase
from torch import Tensor

from dgacrl import keys
from dgacrl.data.episode import episode_from_steps, make_meta
from dgacrl.data.windows import EpisodeWindows, WindowConfig
from dgacrl.dgac import DGACConfig, DGACTransform
from dgacrl.dgac import candidates as C
from dgacrl.geometry import CLOSURE, HAND_DIM, NUM_HANDS, POS
from dgacrl.world_state import effector_point_count

logger = logging.getLogger(__name__)

#: kinds of the probe's candidate chunks, in the order ``probe_chunks`` lays them out
KINDS = ("executed", "offset", "closure", "dgac")
#: position offsets of the ``offset`` perturbations: magnitude drawn uniformly in this range (m)
OFFSET_RANGE = (0.02, 0.05)
#: a candidate "moves" its state when its true endpoint displacement exceeds this (m, mean over points)
MOVING = 0.01
#: the most reference windows DGAC's bank holds in the probe (evenly subsampled beyond)
MAX_BANK = 4000
#: the keys of a state V reads (``ValueModel.forward``), kept per candidate by ``keep_states``
VALUE_INPUTS = (keys.TOKENS, keys.TOKEN_MASK, keys.POINTS, keys.POINT_VISIBLE, keys.WRIST, keys.INSTRUCTION_ID,
                keys.LANG)


# --- policies that can be snapshot and continued ------------------------------------------------------
class Continuation(Protocol):
    """What the probe needs of the policy that plays the episode and continues after a candidate."""

    def start(self, seed: int) -> None: ...  # a new episode with seed ``seed``
    def save(self) -> object: ...  # the policy's state (restored by ``load``)
    def load(self, saved: object, seed: int) -> None: ...  # back to ``saved``, noise reseeded with ``seed``
    def observe(self, obs: dict) -> None: ...  # an observation the policy did not act on (a candidate step)
    def act(self, obs: dict) -> np.ndarray: ...


class PolicyContinuation:
    """A ``PolicyActor`` (``improve.rollouts.make_actor``): its state is the history of frames."""

    def __init__(self, actor):
        self.actor = actor

    def start(self, seed: int) -> None:
        self.actor.reset()
        self.actor.generator.manual_seed(seed)  # rollouts do not depend on the analysis (paired across models)

    def save(self) -> list:
        return list(self.actor.history.frames)

    def load(self, saved: list, seed: int) -> None:
        self.actor.reset()
        self.actor.history.frames = list(saved)
        self.actor.generator.manual_seed(seed)

    def observe(self, obs: dict) -> None:
        self.actor.history.push(obs)

    def act(self, obs: dict) -> np.ndarray:
        return self.actor.act(obs)


class ExpertContinuation:
    """A scripted expert (``experts.WaypointExpert``, e.g. the human of the human videos) built per episode
    by ``make(seed)``; its state is a copy of the expert (phase, noise generator). After a candidate chunk
    it re-plans its commanded pose from the measured wrist (as at the start of an episode)."""

    def __init__(self, make: Callable[[int], object]):
        self.make, self.expert = make, None

    def start(self, seed: int) -> None:
        self.expert = self.make(seed)

    def save(self) -> object:
        return copy.deepcopy(self.expert)

    def load(self, saved: object, seed: int) -> None:
        self.expert = copy.deepcopy(saved)
        self.expert._cmd_pos = None  # WaypointExpert re-initializes its command from the measured wrist

    def observe(self, obs: dict) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return self.expert.act(obs)


class Snapshot(NamedTuple):
    """A state to return to: the env's ``snapshot()``, the policy's ``save()`` and the observation o_t."""

    env: dict
    policy: object
    obs: dict


class Episode:
    """A rollout of ``policy`` from ``env.reset(seed)`` with a ``Snapshot`` at every ``stride``-th step (only
    at ``steps`` if given): ``frames`` (o_0..o_T), ``actions`` (the last repeated), ``rewards``, ``success``,
    ``invalid``, ``seed``, ``snapshots {t: Snapshot}``."""

    def __init__(self, env, policy: Continuation, seed: int, stride: int, steps: set[int] | None = None):
        base, self.seed = env.unwrapped, int(seed)
        obs, _ = env.reset(seed=seed)
        policy.start(seed)
        self.frames, self.actions, self.rewards, self.snapshots = [obs], [], [0.0], {}
        self.invalid, t, info = False, 0, {keys.SUCCESS: False}
        while True:
            if t % stride == 0 and (steps is None or t in steps):
                self.snapshots[t] = Snapshot(base.snapshot(), policy.save(), obs)
            action = policy.act(obs)
            obs, reward, terminated, truncated, info = env.step(action)
            if info[keys.INVALID]:
                self.invalid = True
                break
            self.frames.append(obs)
            self.actions.append(np.asarray(action, np.float32))
            self.rewards.append(float(reward))
            t += 1
            if terminated or truncated:
                break
        self.success = bool(info[keys.SUCCESS]) and not self.invalid
        if self.actions:
            self.actions.append(self.actions[-1])


def episode_windows(ep: Episode, env, window: WindowConfig, vocab, source: str) -> EpisodeWindows:
    """The training windows of a recorded ``Episode`` of ``env`` (on-disk format, ``source`` in its meta)."""
    base = env.unwrapped
    K, T_cam = base.camera_matrices(120, 160)
    td = episode_from_steps(ep.frames, ep.actions, ep.rewards, T_cam)
    meta = make_meta(len(ep.frames), ep.success, base.instruction, base.task.name, base.embodiment.name,
                     base.control_dt, K, source=source, seed=ep.seed)
    return EpisodeWindows([(td, meta)], window, vocab)


class Outcome(NamedTuple):
    """``execute_chunk``'s result: ``success`` after the continuation, ``subgoal`` at the chunk's end,
    ``frames`` the observations o_{t+1}..o_{t+played} the chunk produced, ``played`` its steps (< H if the
    episode ended)."""

    success: bool
    subgoal: int
    frames: list
    played: int


@torch.no_grad()
def execute_chunk(env, policy: Continuation, snapshot: Snapshot, chunk: np.ndarray, seed: int) -> Outcome:
    """From ``snapshot``: play ``chunk [H, 20]`` open loop, then ``policy`` to the episode's end (its noise
    reseeded with ``seed``, the same for every chunk of a state)."""
    env.unwrapped.restore(snapshot.env)
    policy.load(snapshot.policy, seed)
    info, done, obs, frames = {keys.SUCCESS: False, keys.INVALID: False}, False, snapshot.obs, []
    for a in chunk:
        policy.observe(obs)
        obs, _, terminated, truncated, info = env.step(a)
        frames.append(obs)
        done = terminated or truncated or bool(info[keys.INVALID])
        if done:
            break
    subgoal = int(info.get(keys.SUBGOAL, 0))
    while not done:
        obs, _, terminated, truncated, info = env.step(policy.act(obs))
        done = terminated or truncated or bool(info[keys.INVALID])
    return Outcome(bool(info[keys.SUCCESS]) and not bool(info[keys.INVALID]), subgoal, frames, len(frames))


# --- candidate chunks ----------------------------------------------------------------------------------
def perturb_chunk(chunk: np.ndarray, kind: str, rng: np.random.Generator) -> np.ndarray:
    """``chunk [H, 20] -> [H, 20]``: ``offset`` shifts both hands' positions by a random direction and a
    magnitude in ``OFFSET_RANGE``, ramped in linearly (full at the last step); ``closure`` flips every
    closure ``c -> 1 - c``."""
    out = np.array(chunk, dtype=np.float32, copy=True)
    pos = [HAND_DIM * h + i for h in range(NUM_HANDS) for i in range(POS.start, POS.stop)]
    if kind == "offset":
        d = rng.normal(size=3)
        d *= rng.uniform(*OFFSET_RANGE) / max(float(np.linalg.norm(d)), 1e-9)
        ramp = np.arange(1, len(out) + 1, dtype=np.float32)[:, None] / len(out)
        out[:, pos] += ramp * np.tile(d, NUM_HANDS).astype(np.float32)
    elif kind == "closure":
        cl = [HAND_DIM * h + CLOSURE for h in range(NUM_HANDS)]
        out[:, cl] = 1.0 - out[:, cl]
    else:
        raise ValueError(f"unknown perturbation {kind!r}; valid: 'offset', 'closure'")
    return out


def probe_chunks(executed: np.ndarray, composed: np.ndarray | None, k: int,
                 rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
    """``k`` candidate chunks ``[k, H, 20]`` of one state and their kinds (``KINDS``): the executed chunk,
    then perturbations of it (offset, offset, closure, ...), then the rows of ``composed [n, H, 20]``
    (DGAC's candidates, at most ``k - 1``; None where no reference was retrieved)."""
    n_dgac = 0 if composed is None else min(len(composed), k - 1)
    kinds = ["executed"] + [("offset", "offset", "closure")[i % 3] for i in range(k - 1 - n_dgac)] + ["dgac"] * n_dgac
    chunks = [np.asarray(executed, np.float32)]
    chunks += [perturb_chunk(executed, kind, rng) for kind in kinds[1 : k - n_dgac]]
    chunks += [np.asarray(c, np.float32) for c in (composed[:n_dgac] if n_dgac else [])]
    return np.stack(chunks), kinds


# --- within-state figures (pure) -----------------------------------------------------------------------
class PairCount(NamedTuple):
    pairs: int  # within-state pairs whose outcomes differ
    accuracy: float  # share where the successful one has the higher score (ties count 1/2); NaN if no pair


def pair_accuracy(score: np.ndarray, success: np.ndarray, keep: np.ndarray | None = None) -> PairCount:
    """``score [S, K]``, ``success [S, K]`` (bool; NaN scores are skipped) -> the within-state pairs with
    different outcomes and the share in which the successful candidate has the higher score. ``keep
    [S, K, K]`` (bool, symmetric): count only the pairs (i, j) it marks (``pair_classes``)."""
    score, success = np.asarray(score, float), np.asarray(success, bool)
    ok = ~np.isnan(score)
    win = ok[:, :, None] & ok[:, None, :] & success[:, :, None] & ~success[:, None, :]  # [S, K, K]: i won, j lost
    if keep is not None:
        win &= np.asarray(keep, bool)
    pairs = int(win.sum())
    diff = score[:, :, None] - score[:, None, :]
    right = float((win & (diff > 0)).sum() + 0.5 * (win & (diff == 0)).sum())
    return PairCount(pairs, right / pairs if pairs else float("nan"))


#: the classes of within-state pairs ``pair_classes`` tells apart
PAIR_CLASSES = ("closure", "dgac_vs_dgac", "other")


def pair_classes(kinds: list[list[str]]) -> dict[str, np.ndarray]:
    """``kinds [S][K]`` (candidate kinds) -> ``{class: keep [S, K, K]}`` for ``pair_accuracy``: ``closure``
    (a closure flip is one of the two: does the prediction know what the gripper does?), ``dgac_vs_dgac`` (two
    of DGAC's composed candidates: the choice DGAC itself makes) and ``other``."""
    k = np.asarray(kinds)
    closure = (k == "closure")[:, :, None] | (k == "closure")[:, None, :]
    dgac = (k == "dgac")[:, :, None] & (k == "dgac")[:, None, :]
    return {"closure": closure, "dgac_vs_dgac": dgac & ~closure, "other": ~closure & ~dgac}


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman rank correlation of ``x [n]`` and ``y [n]`` (average ranks for ties); NaN if either is
    constant or ``n < 2``."""
    x, y = np.asarray(x, float).ravel(), np.asarray(y, float).ravel()
    if len(x) < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    return float(np.corrcoef(rankdata(x), rankdata(y))[0, 1])


def _nanmean(x) -> float:
    x = np.asarray(x, float)
    x = x[~np.isnan(x)]
    return float(x.mean()) if len(x) else float("nan")


#: point groups of the figures: every row of ``P_t``, the props' rows, the effector's rows
GROUPS = ("all", "object", "effector")


def point_groups(tokens: Tensor, n_points: int) -> dict[str, np.ndarray]:
    """``tokens [Lz, D]`` of a state, ``Lp`` -> ``{group: [Lp] bool}`` (``GROUPS``): the last
    ``hands * EFFECTOR_POINTS`` rows of ``P_t`` are the effector's (``dgacrl.world_state``), ``hands`` the
    number of effector tokens; ``effector`` is left out when the state has none."""
    n_eff = effector_point_count(tokens)
    eff = np.zeros(n_points, bool)
    eff[n_points - n_eff :] = n_eff > 0
    out = {"all": np.ones(n_points, bool), "object": ~eff, "effector": eff}
    return out if n_eff else {g: out[g] for g in ("all", "object")}


# --- per state ------------------------------------------------------------------------------------------
@dataclass
class StateRecord:
    """One probed state with its ``K`` candidates (arrays ``[K]`` unless noted; errors in metres, points of
    ``group`` at the predicted endpoint t+H-1)."""

    seed: int
    step: int
    recoverable: bool
    kinds: list[str]
    success: np.ndarray  # bool, after the continuation
    subgoal: np.ndarray  # at the chunk's end
    v_of_f: np.ndarray  # V(f(o, a)) via score_candidates
    v_of_real: np.ndarray  # V of the state the chunk really reached (t+H-1)
    replay_exact: bool  # the executed chunk reproduced the recorded episode
    error_f: dict[str, np.ndarray]  # group -> [K] f's endpoint error with the candidate's own chunk
    error_cross: dict[str, np.ndarray]  # group -> [K, K]: [n, m] = f given chunk m against the truth of n
    disp_true: dict[str, np.ndarray]  # group -> [K] true endpoint displacement from o_t (mean over points) =
    #                                   the error of copying o_t's points (copy-last)
    disp_pred: dict[str, np.ndarray]  # group -> [K] predicted displacement
    #: V's inputs for the states the chunks really reached (``reached``, t+H-1) and for f's predictions of
    #: them (``predicted``: tokens, mask, points, visible, wrist of ``score_candidates``), ``[K]`` each, and
    #: the chunks (``chunks [K, H, 20]``), plain tensors; kept only with ``run_probe(keep_states=True)``
    #: (``dgacrl probe dump=FILE``)
    states: dict[str, dict[str, Tensor]] | None = None


def _group_figures(p_now: Tensor, p_true: Tensor, p_hat: Tensor, rows: np.ndarray) -> dict[str, np.ndarray]:
    """``p_now [Lp, 3]`` (o_t), ``p_true [K, Lp, 3]``, ``p_hat [K, Lp, 3]`` endpoints, ``rows [Lp]`` ->
    ``error_f [K], error_cross [K, K], disp_true [K], disp_pred [K]`` over ``rows``."""
    r = torch.as_tensor(rows)
    now, true, hat = p_now[r], p_true[:, r], p_hat[:, r]
    cross = (hat[None] - true[:, None]).norm(dim=-1).mean(-1)  # [K(true), K(pred)]
    return {"error_f": cross.diagonal().numpy(), "error_cross": cross.numpy(),
            "disp_true": (true - now).norm(dim=-1).mean(-1).numpy(),
            "disp_pred": (hat - now).norm(dim=-1).mean(-1).numpy()}


@torch.no_grad()
def probe_state(setup: ProbeSetup, transform: DGACTransform, ep: Episode, step: int, win: TensorDictBase,
                ref: int, recoverable: bool, k: int, rng: np.random.Generator,
                generator: torch.Generator, keep_states: bool = False) -> StateRecord:
    """State ``step`` of ``ep`` (window ``win [1]`` of the recorded episode, bank reference ``ref``, -1: none):
    ``k`` candidates executed from the snapshot, true futures read from windows of the episodes they
    produced, predictions and values from f and V as DGAC computes them."""
    f, value, window = setup.models["dynamics"], setup.models["value"], setup.window
    composed = transform.candidates(win, torch.tensor([ref]))[0][0].numpy() if ref >= 0 else None
    executed = win[keys.ACTION_CHUNK][0].numpy()
    chunks, kinds = probe_chunks(executed, composed, k, rng)
    cseed = int(rng.integers(2**31))
    outcomes = [execute_chunk(setup.env, setup.policy, ep.snapshots[step], c, cseed) for c in chunks]
    t_end = min(step + outcomes[0].played, len(ep.frames) - 1)
    replay = all(np.array_equal(outcomes[0].frames[-1][key], ep.frames[t_end][key]) for key in ep.frames[t_end])

    # the episodes the candidates produced: recorded frames up to t, then the candidate's own
    t0 = max(0, step - window.history + 1)
    episodes = []
    for c, out in zip(chunks, outcomes, strict=True):
        frames = ep.frames[t0 : step + 1] + out.frames
        actions = list(ep.actions[t0:step]) + list(c[: out.played]) + [c[max(out.played - 1, 0)]]
        episodes.append((episode_from_steps(frames, actions, [0.0] * len(frames), setup.extrinsics),
                         make_meta(len(frames), out.success, setup.instruction, setup.task, setup.embodiment,
                                   setup.control_dt, setup.intrinsics, source="probe")))
    ds = EpisodeWindows(episodes, window, setup.vocab)
    at_t = ds.ep_start + (step - t0)
    real = ds.__getitems__(at_t)
    reached = ds.__getitems__(torch.minimum(at_t + window.chunk - 1, ds.ep_start + ds.ep_len - 1))

    cand = torch.as_tensor(chunks)[None]  # [1, K, H, 20]
    noise = C.draw_noise(generator, 1, k, tuple(cand.shape[2:]), (f.Lz, f.D), (f.Lp, f.Hp))
    steps = transform.cfg.dynamics_steps
    pose = transform.cfg.wrist_pose
    v_of_f = C.score_candidates(f, value, win, cand, noise.eps_z, noise.eps_p, steps, pose)[0].numpy()
    z_hat, p_hat = f.predict(win, cand, steps=steps, noise=(noise.eps_z, noise.eps_p))
    v_of_real = value(reached).float().numpy()
    states = None
    if keep_states:
        states = {"chunks": cand[0].float().clone(),
                  "current": {key: real[key].clone() for key in VALUE_INPUTS if key in real.keys()},
                  "reached": {key: reached[key].clone() for key in VALUE_INPUTS if key in reached.keys()},
                  "predicted": {keys.TOKENS: z_hat[0].float(), keys.TOKEN_MASK: win[keys.TOKEN_MASK].expand(k, -1),
                                keys.POINTS: p_hat[0].float(),
                                keys.POINT_VISIBLE: torch.ones(p_hat.shape[1:-1], dtype=torch.bool),
                                keys.WRIST: C.predicted_wrist(win, z_hat.float(), cand, pose)[0]}}
        for key in (keys.INSTRUCTION_ID, keys.LANG):
            if key in win.keys():
                states["predicted"][key] = win[key].expand(k, *win[key].shape[1:])

    p_now = win[keys.POINTS][0, :, -1]
    groups = point_groups(win[keys.TOKENS][0], p_now.shape[0])
    figs = {g: _group_figures(p_now, real[keys.FUTURE_POINTS][:, :, -1], p_hat[0, :, :, -1].float(), rows)
            for g, rows in groups.items()}
    return StateRecord(seed=ep.seed, step=step, recoverable=recoverable, kinds=kinds,
                       success=np.array([o.success for o in outcomes]), subgoal=np.array([o.subgoal for o in outcomes]),
                       v_of_f=v_of_f, v_of_real=v_of_real, replay_exact=bool(replay), states=states,
                       **{name: {g: fg[name] for g, fg in figs.items()}
                          for name in ("error_f", "error_cross", "disp_true", "disp_pred")})


# --- summary ---------------------------------------------------------------------------------------------
@dataclass
class DynamicsFigures:
    """f's endpoint point error (m, mean over points, then over candidates): with the candidate's own chunk
    (``error_true``), with another candidate of the same state (``error_other_same_state``), copying o_t
    (``copy_last``); ``moving_*`` the same over candidates whose points move more than ``MOVING``."""

    error_true: float
    error_other_same_state: float
    copy_last: float
    moving_candidates: int
    moving_error_true: float
    moving_error_other_same_state: float
    moving_copy_last: float


@dataclass
class SpearmanFigures:
    """Rank correlation of predicted and true endpoint displacement: mean over states of the within-state
    correlation over the ``K`` candidates (states where both vary), and pooled over all candidates."""

    within_state: float
    within_state_states: int
    pooled: float


@dataclass
class PairAccuracy:
    """Share of the ``pairs`` (within-state, different outcomes) where the candidate with the higher score
    succeeded: ``v_of_f`` = V(f(o, a)) (DGAC's selection), ``v_of_real`` = V of the really reached state."""

    v_of_f: float
    v_of_real: float


@dataclass
class ProbeResult:
    """What ``dgacrl probe`` writes (``probe.json``); ``dynamics``/``spearman`` per point group under
    ``groups`` (``object``, ``effector``), ``dynamics`` at the top over all points of ``P_t``."""

    states: int
    candidates_per_state: int
    pairs: int
    pair_accuracy: PairAccuracy
    dynamics: DynamicsFigures
    groups: dict[str, dict]
    success_rate: dict[str, float]  # per candidate kind, after the continuation
    candidates_by_kind: dict[str, int]
    states_with_dgac: int
    recoverable_states: int
    replay_exact: int
    v_real_correlation_within_state: float  # mean Pearson of V(f) and V(real) over a state's candidates
    #: ``pairs``, ``v_of_f``, ``v_of_real`` per class of pair (``pair_classes``: closure flips, DGAC vs DGAC, other)
    pair_accuracy_by_class: dict[str, dict] = field(default_factory=dict)
    #: DGAC's max-selection among its candidates (``SelectionFigures``): success picked vs a random pick, optimism
    selection: dict = field(default_factory=dict)
    settings: dict = field(default_factory=dict)
    seconds: float = float("nan")

    def to_json(self) -> dict:
        return asdict(self)

    def lines(self) -> list[str]:
        """A short human-readable summary."""
        d, p = self.dynamics, self.pair_accuracy
        lines = [f"{self.states} states x {self.candidates_per_state} candidates ({self.states_with_dgac} with "
                 f"DGAC candidates, {self.recoverable_states} recoverable), {self.pairs} pairs with different "
                 f"outcomes; replay exact {self.replay_exact}/{self.states}",
                 f"pair accuracy: V(f(o,a)) {p.v_of_f:.1%}, V(real) {p.v_of_real:.1%}; "
                 + ", ".join(f"{c} ({b['pairs']}) {b['v_of_f']:.1%} / {b['v_of_real']:.1%}"
                             for c, b in self.pair_accuracy_by_class.items()),
                 f"f endpoint error: {100 * d.error_true:.2f} cm, other chunk of the state "
                 f"{100 * d.error_other_same_state:.2f} cm, copy-last {100 * d.copy_last:.2f} cm; moving "
                 f"({d.moving_candidates}): {100 * d.moving_error_true:.2f} / "
                 f"{100 * d.moving_error_other_same_state:.2f} / {100 * d.moving_copy_last:.2f} cm"]
        for g, fig in self.groups.items():
            s = fig["spearman"]
            lines.append(f"{g} displacement Spearman: within state {s['within_state']:.2f} "
                         f"({s['within_state_states']} states), pooled {s['pooled']:.2f}")
        lines.append("success by kind: " + ", ".join(f"{k} {v:.0%}" for k, v in self.success_rate.items()))
        s = self.selection
        if s and s["states"]:
            lines.append(f"DGAC's max-selection ({s['states']} states): success {s['success_selected']:.0%} picked vs "
                         f"{s['success_mean']:.0%} a random candidate, {s['success_best']:.0%} a perfect pick; "
                         f"V(f) - V(real) {s['optimism_selected']:+.3f} "
                         f"picked vs {s['optimism_mean']:+.3f} on average (max-over-N bias {s['max_over_n_bias']:+.3f})")
        return lines


def _dynamics(records: list[StateRecord], group: str) -> DynamicsFigures:
    recs = [r for r in records if group in r.error_f]
    if not recs:
        nan = float("nan")
        return DynamicsFigures(nan, nan, nan, 0, nan, nan, nan)
    true = np.concatenate([r.error_f[group] for r in recs])
    copy_last = np.concatenate([r.disp_true[group] for r in recs])
    other = np.concatenate([(r.error_cross[group].sum(1) - r.error_f[group]) / max(len(r.kinds) - 1, 1)
                            for r in recs])
    moving = np.concatenate([r.disp_true[group] for r in recs]) > MOVING
    m = lambda x, sel=slice(None): _nanmean(x[sel])  # noqa: E731
    return DynamicsFigures(m(true), m(other), m(copy_last), int(moving.sum()), m(true, moving), m(other, moving),
                           m(copy_last, moving))


def _spearman(records: list[StateRecord], group: str) -> SpearmanFigures:
    recs = [r for r in records if group in r.disp_true]
    within = [spearman(r.disp_pred[group], r.disp_true[group]) for r in recs]
    within = [w for w in within if not math.isnan(w)]
    pooled = spearman(np.concatenate([r.disp_pred[group] for r in recs]) if recs else [],
                      np.concatenate([r.disp_true[group] for r in recs]) if recs else [])
    return SpearmanFigures(_nanmean(within), len(within), pooled)


@dataclass
class SelectionFigures:
    """DGAC's max-selection among its composed candidates (states with >= 2 of them): what it picks, and how
    optimistic its predicted value is. Values are V's (same scale as V(o_t)); success after the continuation."""

    states: int
    success_selected: float  # success of the candidate V(f(o, a)) ranks first
    success_mean: float  # mean success of the state's DGAC candidates (a random pick, V3)
    success_best: float  # a state has a DGAC candidate that succeeds (a perfect pick)
    optimism_selected: float  # V(f(o, a*)) - V(real reached by a*): predicted minus really reached, selected
    optimism_mean: float  # the same averaged over all DGAC candidates
    max_over_n_bias: float  # optimism_selected - optimism_mean: what taking the max over N adds


def selection_figures(v_f: np.ndarray, v_real: np.ndarray, success: np.ndarray,
                      kinds: list[list[str]]) -> SelectionFigures:
    """``v_f, v_real, success [S, K]`` and ``kinds [S][K]`` -> ``SelectionFigures`` over the states with at
    least two ``dgac`` candidates (NaN figures where there are none)."""
    sel, mean, best_any, opt_sel, opt_mean = [], [], [], [], []
    for s, ks in enumerate(kinds):
        rows = np.array([i for i, kind in enumerate(ks) if kind == "dgac"], int)
        if len(rows) < 2:
            continue
        best = rows[int(np.argmax(v_f[s, rows]))]
        sel.append(float(success[s, best]))
        mean.append(float(success[s, rows].mean()))
        best_any.append(float(success[s, rows].max()))
        opt_sel.append(float(v_f[s, best] - v_real[s, best]))
        opt_mean.append(float((v_f[s, rows] - v_real[s, rows]).mean()))
    m = _nanmean
    return SelectionFigures(len(sel), m(sel), m(mean), m(best_any), m(opt_sel), m(opt_mean), m(opt_sel) - m(opt_mean))


def summarize(records: list[StateRecord], settings: dict | None = None, seconds: float = float("nan")) -> ProbeResult:
    """The probe's figures over ``records`` (see ``ProbeResult``)."""
    k = len(records[0].kinds) if records else 0
    success = np.array([r.success for r in records], bool).reshape(len(records), k)
    v_f = np.array([r.v_of_f for r in records]).reshape(len(records), k)
    v_real = np.array([r.v_of_real for r in records]).reshape(len(records), k)
    by_f, by_real = pair_accuracy(v_f, success), pair_accuracy(v_real, success)
    by_class = {}
    for name, keep in (pair_classes([r.kinds for r in records]) if records else {}).items():
        f_c = pair_accuracy(v_f, success, keep)
        by_class[name] = {"pairs": f_c.pairs, "v_of_f": f_c.accuracy,
                          "v_of_real": pair_accuracy(v_real, success, keep).accuracy}
    kinds = np.array([kind for r in records for kind in r.kinds])
    flat = success.ravel()
    groups = [g for g in GROUPS[1:] if any(g in r.error_f for r in records)]
    corr = [np.corrcoef(r.v_of_f, r.v_of_real)[0, 1] for r in records
            if np.ptp(r.v_of_f) > 0 and np.ptp(r.v_of_real) > 0]
    return ProbeResult(
        states=len(records), candidates_per_state=k, pairs=by_f.pairs,
        pair_accuracy=PairAccuracy(by_f.accuracy, by_real.accuracy),
        dynamics=_dynamics(records, "all"),
        groups={g: {"dynamics": asdict(_dynamics(records, g)), "spearman": asdict(_spearman(records, g))}
                for g in groups},
        success_rate={kind: float(flat[kinds == kind].mean()) for kind in KINDS if (kinds == kind).any()},
        candidates_by_kind={kind: int((kinds == kind).sum()) for kind in KINDS if (kinds == kind).any()},
        states_with_dgac=sum("dgac" in r.kinds for r in records),
        recoverable_states=sum(r.recoverable for r in records),
        replay_exact=sum(r.replay_exact for r in records),
        v_real_correlation_within_state=_nanmean(corr), pair_accuracy_by_class=by_class,
        selection=asdict(selection_figures(v_f, v_real, success, [r.kinds for r in records])),
        settings=dict(settings or {}), seconds=seconds)


# --- what to probe: models, reference bank, env and the continuing policy -----------------------------
@dataclass
class ProbeSetup:
    """Everything ``run_probe`` needs. ``models``: ``policy``, ``dynamics``, ``value``; ``window``: the
    windows' config (its ``indicator`` is the one DGAC and the policy use); ``bank``: D_succ windows ``[M]``;
    ``policy``: the policy that plays the episodes and continues after each candidate."""

    models: dict
    window: WindowConfig
    vocab: object
    bank: TensorDictBase
    dgac: DGACConfig
    env: object
    policy: Continuation
    task: str
    embodiment: str
    instruction: str
    stride: int  # candidate states are every stride-th step (DGAC repairs every repair_stride-th window)
    source: dict  # what was probed (run/iteration or bundle/data), recorded in the result's settings

    def __post_init__(self) -> None:
        base = self.env.unwrapped
        self.intrinsics, self.extrinsics = base.camera_matrices(120, 160)
        self.control_dt, self.max_steps = base.control_dt, base.task.max_steps


def dgac_config(schema, **overrides) -> DGACConfig:
    """``DGACConfig`` from a ``config.DGACSchema`` (a run's ``dgac`` settings) with ``overrides``."""
    return DGACConfig.from_schema(schema, **overrides)


def bank_windows(episodes: list, window: WindowConfig, vocab, limit: int | None = MAX_BANK) -> TensorDictBase:
    """D_succ windows ``[M]`` of ``episodes`` (all frames, evenly subsampled to at most ``limit``; None: all)."""
    ds = EpisodeWindows(episodes, window, vocab)
    n = len(ds)
    idx = torch.arange(n) if limit is None or n <= limit else torch.linspace(0, n - 1, limit).round().long()
    return ds.__getitems__(idx)


def run_iterations(run: str | Path) -> list[int]:
    """The iterations ``k`` of a ``dgacrl improve`` run whose models at DGAC time (``iterK/fv.pt``) exist."""
    return sorted(int(p.parent.name[4:]) for p in Path(run).glob("iter*/fv.pt") if p.parent.name[4:].isdigit())


def run_settings(run: str | Path):
    """The run's ``ImproveConfig``: ``improve.loop.read_run``, i.e. the settings its ``stages.json`` recorded;
    for a run made before they were recorded, the ``dgac``, ``execute`` and ``profile.repair_stride`` of its
    Hydra config (``.hydra/config.yaml`` in the run or its ``hydra/`` directory) where one is found, else
    ``ImproveConfig``'s defaults. ``(cfg, done, source)``."""
    from omegaconf import OmegaConf

    from dgacrl.config import DGACSchema
    from dgacrl.improve.loop import STAGES_FIX, read_run
    from dgacrl.improve.run_files import read_json

    cfg, done = read_run(run)
    if (read_json(Path(run) / "stages.json", STAGES_FIX)["config"].get("settings") or {}).get("dgac"):
        return cfg, done, str(Path(run) / "stages.json")
    for path in (Path(run) / ".hydra" / "config.yaml", Path(run) / "hydra" / ".hydra" / "config.yaml"):
        if path.is_file():
            saved = OmegaConf.to_container(OmegaConf.load(path), resolve=False)
            known = {k: v for k, v in (saved.get("dgac") or {}).items() if k in DGACSchema.__dataclass_fields__}
            cfg.dgac = DGACSchema(**known)
            cfg.execute = saved.get("execute", cfg.execute)
            stride = (saved.get("profile") or {}).get("repair_stride")
            cfg.profile = replace(cfg.profile, repair_stride=int(stride)) if stride else cfg.profile
            return cfg, done, str(path)
    return cfg, done, "ImproveConfig defaults (no .hydra/config.yaml found)"


def load_iteration(run: Path, k: int, cfg=None):
    """``(cfg, models, info, guidance, D_succ episodes, D_fail episodes)`` of iteration ``k`` of ``run``: the
    models at the moment DGAC ran (``iterK/fv.pt``: the policy that collected the iteration's rollouts, f
    and V fine-tuned; for a method that does not fine-tune them, ``Method.uses_values``, the bundle the iteration
    started from) and the demos and rollouts of iterations <= k."""
    from dgacrl.improve.loop import open_store, read_run, start_bundle
    from dgacrl.improve.methods import get_method
    from dgacrl.train.bundle import load_bundle

    if cfg is None:
        cfg, done = read_run(run)
    else:
        done = read_run(run)[1]
    fv = Path(run) / f"iter{k}" / "fv.pt"
    if not fv.is_file() and not get_method(cfg.method).uses_values and (Path(run) / f"iter{k}").is_dir():
        fv = start_bundle(run, k)  # f and V as the iteration began
    if not fv.is_file():
        raise FileNotFoundError(f"{fv} is missing: run {run} has no iteration {k} (a loop method, finished "
                                "past its fine-tuning step, is needed).")
    models, info = load_bundle(fv)
    guidance = 1.0 if k == 1 else done[f"iter{k - 1}"]["guidance"]
    store = open_store(cfg, info)
    try:
        sources = ("demo",) + tuple(f"rollout_iter{j}" for j in range(1, k + 1))
        succ = store.episodes("success", sources=sources, require=True)
        fail = store.episodes("fail", sources=sources)
    finally:
        store.close()
    return cfg, models, info, guidance, succ, fail


def setup_from_loop(cfg, models: dict, info: dict, succ: list, guidance: float, seed: int,
                    source: dict | None = None) -> ProbeSetup:
    """A ``ProbeSetup`` for the loop's models in memory: ``cfg`` the run's ``ImproveConfig``, ``models`` /
    ``info`` a bundle's (policy that collects the rollouts, f and V as DGAC uses them), ``succ`` D_succ
    episodes, ``guidance`` the policy's CFG weight; the policy continues with I = 1 as in the rollouts."""
    from dgacrl.improve import run_setup
    from dgacrl.improve.rollouts import make_actor

    for m in models.values():
        m.eval()
    window, vocab = replace(info["window"], indicator=1), info["vocab"]
    env = run_setup.run_env(cfg, info)
    actor = make_actor(models["policy"], info, run_setup.task_instruction(cfg), guidance=guidance, seed=seed,
                       execute=cfg.execute)
    base = env.unwrapped
    return ProbeSetup(models=models, window=window, vocab=vocab, bank=bank_windows(succ, window, vocab),
                      dgac=dgac_config(cfg.dgac, indicator=1), env=env, policy=PolicyContinuation(actor),
                      task=base.task.name, embodiment=base.embodiment.name, instruction=base.instruction,
                      stride=cfg.profile.repair_stride, source=dict(source or {}, guidance=guidance))


def setup_from_run(run: str | Path, iteration: int, seed: int) -> ProbeSetup:
    """Iteration ``iteration`` of a finished (or past that iteration's fine-tuning) ``dgacrl improve`` run."""
    from dgacrl.improve.iteration import dgac_inputs

    cfg, _, where = run_settings(run)
    cfg, models, info, guidance, succ, _ = load_iteration(Path(run), iteration, cfg)
    models = dgac_inputs(cfg, models, None, run)[0]  # the V DGAC used (dgac.value)
    return setup_from_loop(cfg, models, info, succ, guidance, seed,
                           {"run": str(run), "iteration": iteration, "settings_from": where})


def setup_from_bundle(bundle: str | Path, data: str | Path, task: str, seed: int) -> ProbeSetup:
    """A pretrained bundle (``dgacrl pretrain``) and its human corpus: the states are the scripted human's
    (the floating hand, ``experts.human_recorder``) on fresh seeds, performed like the corpus
    (``sample_spec``), and the human continues after each candidate; D_succ is the corpus's successful
    episodes; DGAC conditions on the bundle's indicator (null for human videos)."""
    from dgacrl.config import DGACSchema, HumanVariabilityConfig
    from dgacrl.data.episode import list_episodes, load_episode
    from dgacrl.envs import make_env
    from dgacrl.experts.human_recorder import EMBODIMENT, make_human_expert, sample_spec
    from dgacrl.train.bundle import load_bundle

    models, info = load_bundle(bundle)
    for m in models.values():
        m.eval()
    window, vocab = info["window"], info["vocab"]
    succ = [e for e in (load_episode(p) for p in list_episodes(data)) if e[1]["success"]]
    if not succ:
        raise ValueError(f"data={str(data)!r} has no successful episode: DGAC's reference bank D_succ is empty.")
    env = make_env(task, EMBODIMENT, obs={"history": window.history, "n_points": info["config"].shapes.n_points})
    var = HumanVariabilityConfig()

    def human(ep_seed: int):
        return make_human_expert(env, sample_spec(np.random.default_rng([ep_seed]), {task: 1.0}, var))

    base = env.unwrapped
    return ProbeSetup(models=models, window=window, vocab=vocab, bank=bank_windows(succ, window, vocab),
                      dgac=dgac_config(DGACSchema(), indicator=window.indicator), env=env,
                      policy=ExpertContinuation(human), task=task, embodiment=EMBODIMENT,
                      instruction=base.instruction, stride=5,
                      source={"bundle": str(bundle), "data": str(data), "task": task})


# --- the probe -------------------------------------------------------------------------------------------
def default_dgac_candidates(candidates: int) -> int:
    """DGAC's composed candidates among a state's ``candidates`` when not given: half of them."""
    return max(1, candidates // 2)


def _probe_episodes(setup: ProbeSetup, transform: DGACTransform, episodes: range, quota: int, candidates: int,
                    per_episode: int, seed: int, log: Callable[[str], None] | None,
                    keep_states: bool = False) -> tuple[list[StateRecord], int]:
    """Roll out episodes ``seed + e`` for ``e`` in ``episodes`` until ``quota`` states are probed. Every random
    number of episode ``e`` (its states, perturbations, continuation seed, DGAC's and f's noise) comes from
    generators seeded by ``(seed, e)``, so an episode's records do not depend on how episodes are split."""
    H, t_start = setup.window.chunk, time.perf_counter()
    grid = np.arange(0, max(setup.max_steps - H, 1), setup.stride)
    records: list[StateRecord] = []
    used = 0
    for e in episodes:
        if len(records) >= quota:
            break
        used += 1
        rng, generator = np.random.default_rng([seed, e]), torch.Generator().manual_seed(seed + e)
        transform.manual_seed(seed + e)
        steps = set(int(t) for t in rng.choice(grid, size=min(per_episode, len(grid)), replace=False))
        ep = Episode(setup.env, setup.policy, seed + e, setup.stride, steps)
        usable = sorted(t for t in ep.snapshots if t + H <= len(ep.frames) - 1)
        if ep.invalid or not usable:
            continue
        wins = episode_windows(ep, setup.env, setup.window, setup.vocab, "probe").__getitems__(torch.tensor(usable))
        rel = transform(wins.clone())
        for i, t in enumerate(usable[: quota - len(records)]):
            records.append(probe_state(setup, transform, ep, t, wins[i : i + 1], int(rel[keys.RETRIEVED_INDEX][i]),
                                       bool(rel[keys.RECOVERABLE][i]), candidates, rng, generator,
                                       keep_states))
        if log:
            log(f"[probe] episode {ep.seed}: {'success' if ep.success else 'failure'}, {len(records)}/{quota} "
                f"states, {time.perf_counter() - t_start:.0f} s")
    return records, used


_FORKED: tuple | None = None  # (setup, transform, args) handed to forked workers


def _worker(w: int) -> tuple[list[StateRecord], int]:
    setup, transform, workers, states, max_episodes, candidates, per_episode, seed, log, keep = _FORKED
    torch.set_num_threads(1)
    quota = states // workers + (w < states % workers)
    return _probe_episodes(setup, transform, range(w, max_episodes, workers), quota, candidates, per_episode,
                           seed, log, keep)


def run_probe(setup: ProbeSetup, states: int = 100, candidates: int = 8, per_episode: int = 5,
              seed: int = 5_000_000, workers: int = 1,
              log: Callable[[str], None] | None = logger.info,
              keep_states: bool = False, dgac_candidates: int | None = None) -> tuple[ProbeResult, list[StateRecord]]:
    """Probe ``states`` states (``per_episode`` drawn per rollout, episodes on seeds ``seed``..) with
    ``candidates`` chunks each; returns the figures and the per-state records (sorted by episode, step).
    ``dgac_candidates`` of them (default ``candidates // 2``, at most ``candidates - 1``: the executed chunk
    stays) are DGAC's composed candidates where a reference is retrieved, the rest the executed chunk and its
    perturbations; ``candidates - 1`` probes the choice DGAC itself makes (its pairs: ``dgac_vs_dgac``).
    ``keep_states``: the records keep V's inputs of the reached and the predicted states (``write_dump``).
    ``workers > 1`` splits the episodes over forked processes (one torch thread each; worker ``w`` takes
    episodes ``w, w + workers, ...`` and ``states / workers`` of the states)."""
    global _FORKED
    t_start = time.perf_counter()
    m = setup.models
    n_dgac = default_dgac_candidates(candidates) if dgac_candidates is None else dgac_candidates
    if not 1 <= n_dgac <= candidates - 1:
        raise ValueError(f"dgac_candidates must be in 1..candidates-1={candidates - 1} (the executed chunk stays "
                         f"first), got {dgac_candidates=}")
    cfg = replace(setup.dgac, n_candidates=n_dgac, selection="none", seed=seed)
    transform = DGACTransform(m["policy"], m["dynamics"], m["value"], cfg).set_reference(setup.bank)
    max_episodes = 4 * math.ceil(states / per_episode) + 10
    if workers <= 1:
        records, episodes = _probe_episodes(setup, transform, range(max_episodes), states, candidates, per_episode,
                                            seed, log, keep_states)
    else:
        import multiprocessing

        _FORKED = (setup, transform, workers, states, max_episodes, candidates, per_episode, seed, log, keep_states)
        try:
            with multiprocessing.get_context("fork").Pool(workers) as pool:
                parts = pool.map(_worker, range(workers))
        finally:
            _FORKED = None
        records = sorted((r for part, _ in parts for r in part), key=lambda r: (r.seed, r.step))
        episodes = sum(n for _, n in parts)
    settings = {**setup.source, "states": states, "candidates": candidates, "dgac_candidates": n_dgac,
                "per_episode": per_episode,
                "seed": seed, "workers": workers, "episodes": episodes, "task": setup.task,
                "embodiment": setup.embodiment, "dgac": asdict(cfg), "threads": torch.get_num_threads()}
    return summarize(records, settings, time.perf_counter() - t_start), records


def probe_summary(cfg, models: dict, info: dict, succ: list, guidance: float, states: int = 20,
                  candidates: int = 8, seed: int = 5_000_000) -> dict:
    """The probe's figures for the loop's models in memory (``setup_from_loop``), as a JSON-able dict: what
    ``dgacrl improve`` records per iteration. About 6 CPU-s per state with 8 candidates on the quick
    profile's Box/Franka iteration 1 (docs/dgac.md), in this process (one worker)."""
    setup = setup_from_loop(cfg, models, info, succ, guidance, seed)
    try:
        result, _ = run_probe(setup, states, candidates, per_episode=5, seed=seed, log=None)
    finally:
        setup.env.close()
    return result.to_json()


def probe_bundle_summary(bundle: str | Path, data: str | Path, task: str = "box", states: int = 20,
                         candidates: int = 8, seed: int = 5_000_000) -> dict:
    """``probe_summary`` for a pretrained bundle and its human corpus (``setup_from_bundle``): what
    ``dgacrl pretrain`` records."""
    setup = setup_from_bundle(bundle, data, task, seed)
    try:
        result, _ = run_probe(setup, states, candidates, per_episode=5, seed=seed, log=None)
    finally:
        setup.env.close()
    return result.to_json()


def write_result(result: ProbeResult, path: str | Path) -> Path:
    """Write ``result`` as JSON (NaN as null) to ``path``."""
    def clean(x):
        if isinstance(x, float) and math.isnan(x):
            return None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(clean(result.to_json()), indent=1))
    return path


def write_dump(records: list[StateRecord], path: str | Path, settings: dict) -> Path:
    """The probe's per-state records with V's inputs (``keep_states``) as one ``torch.save`` file of plain
    types and tensors (loadable with ``weights_only=True``): ``{"settings", "records": [{"seed", "step",
    "kinds", "success" [K], "v_of_f" [K], "v_of_real" [K], "chunks" [K, H, 20], "current": {key: [K, ...]} (the
    state at t, the same for every candidate), "reached": {key: [K, ...]}, "predicted": {key: [K, ...]}}]}``. What ``tools/value_ranking.py`` scores other value models on."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = [{"seed": r.seed, "step": r.step, "kinds": list(r.kinds), "success": torch.as_tensor(r.success),
             "v_of_f": torch.as_tensor(r.v_of_f), "v_of_real": torch.as_tensor(r.v_of_real),
             **(r.states or {})} for r in records]
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"settings": json.loads(json.dumps(settings, default=str)), "records": rows}, tmp)
    tmp.replace(path)
    return path


def load_dump(path: str | Path) -> dict:
    """``write_dump``'s file, checked: a clear error for a file without V's inputs."""
    try:
        data = torch.load(path, weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable file gets the same advice
        raise ValueError(f"{path}: not a readable probe dump ({err}); write one with dgacrl probe ... dump=FILE.") from err
    if not isinstance(data, dict) or not data.get("records") or "reached" not in data["records"][0]:
        raise ValueError(f"{path}: no per-state records with V's inputs; write one with dgacrl probe ... dump=FILE.")
    return data


def run_probe_command(cfg) -> ProbeResult:
    """``dgacrl probe``: ``cfg`` a ``config.ProbeConfig`` (validated first)."""
    cfg.validate()
    torch.set_num_threads(cfg.threads)
    if cfg.run is not None:
        iteration = cfg.iteration if cfg.iteration is not None else run_iterations(cfg.run)[-1]
        setup = setup_from_run(cfg.run, iteration, cfg.seed)
        default_out = Path(cfg.run) / "probe.json"
    else:
        setup = setup_from_bundle(cfg.bundle, cfg.data, cfg.task, cfg.seed)
        default_out = Path(cfg.bundle).parent / "probe.json"
    if cfg.reference_frame is not None:  # override of the run's dgac.reference_frame
        setup.dgac = replace(setup.dgac, reference_frame=cfg.reference_frame)
    try:
        result, records = run_probe(setup, cfg.states, cfg.candidates, cfg.per_episode, cfg.seed, cfg.workers,
                                    keep_states=cfg.dump is not None, dgac_candidates=cfg.dgac_candidates)
    finally:
        setup.env.close()
    path = write_result(result, cfg.out or default_out)
    if cfg.dump is not None:
        logger.info(f"[probe] per-state records: {write_dump(records, cfg.dump, result.settings)}")
    for line in result.lines():
        logger.info(f"[probe] {line}")
    logger.info(f"[probe] {result.seconds:.0f} s; {path}")
    return result
