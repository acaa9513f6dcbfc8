"""Action variation that the history does not predict (issue 10, cause 7).

A scripted expert is a deterministic function of the observation within an episode, so a corpus of it has
one action per state and a dynamics model can ignore the action. Human videos (and the robot's own
exploration) do not: people re-aim mid-motion, close a little early or late, miss a grasp and retry,
let go and grasp again. ``VariedExpert`` wraps a ``WaypointExpert`` and adds these events, each drawn
from the episode's own generator (so an episode stays reproducible from its seed):

- ``retarget``: at every ``retarget_every``-th step of a free-space phase (``FREE_SPACE``), with
  probability ``retarget_prob``, the phase's waypoint moves by an offset ~ U(±``retarget_offset``) in x, y
  and U(±``retarget_offset``/2) in z, for the rest of the phase;
- ``closure_early`` / ``closure_late``: each holding phase (close, release: ``0 < hold < 1000``) with
  probability ``closure_timing_prob`` starts k ~ U{1..``closure_shift``} steps early (the phase before it
  ends once the wrist is within k steps of its waypoint) or the closure changes k steps late (the previous
  closure is held for k steps, the phase lasts k steps longer);
- ``near_miss``: each ``descend`` phase with probability ``near_miss_prob`` is first performed towards a
  point ``near_miss_offset`` (m, uniform in the range, random direction in xy) off its waypoint (and
  ``near_miss_height`` above it: 0 for the human, above every object for the robot's open-loop motion); if a ``close`` follows, the hand closes there and re-opens; then it goes back to the
  approach waypoint (the phase before the descent) and descends again;
- ``regrasp``: each ``close`` phase with probability ``regrasp_prob`` is followed by a re-opening, a
  descent to the grasp point again and a second close;
- ``drop``: each ``lift`` that follows a grasp (approach, descend, close) with probability ``drop_prob`` is
  followed by an opening where the lift ended (the object falls), then the grasp again from its approach
  (its waypoints read the object where it landed) and the lift again. Without it the only releases a corpus
  holds are the task's own, at its goal, so a dynamics model can learn *where* objects are let go instead of
  *what opening the hand does* (docs/results.md, "What the closure decides").

``counts`` holds the events that actually happened in the episode (recorded in the episode metadata).
The settings object is any object with (some of) the fields above (``HumanVariabilityConfig``,
``PreContactConfig``; a missing probability counts as 0); ``check_variation`` validates them.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from dgacrl import keys
from dgacrl.experts.waypoints import Phase, WaypointExpert
from dgacrl.geometry import CLOSURE, close_hands

EVENTS = ("retarget", "closure_early", "closure_late", "near_miss", "regrasp", "drop")
#: phases that move the hand through free space (re-targeting them does not touch an object)
FREE_SPACE = frozenset({"approach", "lift", "transport", "retreat", "rise", "over", "reapproach", "up", "raise",
                        "carry", "carry_back", "back_off", "withdraw", "leave"})
#: the phases this module inserts
INSERTED = frozenset({"miss_descend", "miss_close", "reopen", "reapproach", "regrasp_open", "regrasp_descend",
                      "regrasp_close", "drop_open", "drop_approach", "drop_descend", "drop_close", "drop_lift"})
PROBABILITIES = ("retarget_prob", "closure_timing_prob", "near_miss_prob", "regrasp_prob", "drop_prob")
#: the grasp a ``drop`` repeats: these phases, in this order, right before the ``lift``
GRASP = ("approach", "descend", "close")


def check_variation(cfg, prefix: str) -> None:
    """Raise ``ValueError`` naming the setting (``prefix.field``) and how to fix it."""
    for name in PROBABILITIES:
        if hasattr(cfg, name) and not 0.0 <= getattr(cfg, name) <= 1.0:
            raise ValueError(f"{prefix}.{name} must be a probability in [0, 1] (0 disables the event), got "
                             f"{getattr(cfg, name)}.")
    for name in ("retarget_offset",):
        if hasattr(cfg, name) and getattr(cfg, name) < 0:
            raise ValueError(f"{prefix}.{name} must be >= 0 m, got {getattr(cfg, name)}.")
    if hasattr(cfg, "retarget_every") and cfg.retarget_every < 1:
        raise ValueError(f"{prefix}.retarget_every must be >= 1 step (a chunk), got {cfg.retarget_every}.")
    if hasattr(cfg, "closure_shift") and cfg.closure_shift < 1:
        raise ValueError(f"{prefix}.closure_shift must be >= 1 step (set closure_timing_prob=0 to disable), "
                         f"got {cfg.closure_shift}.")
    if hasattr(cfg, "near_miss_offset"):
        lo_hi = list(cfg.near_miss_offset)
        if len(lo_hi) != 2 or not 0.0 <= lo_hi[0] <= lo_hi[1]:
            raise ValueError(f"{prefix}.near_miss_offset must be [lo, hi] m with 0 <= lo <= hi, got {lo_hi}.")


def _shifted(fn, offset: np.ndarray, closure: float | None = None):
    """The waypoint ``fn`` moved by ``offset`` (and with ``closure`` instead of its own, if given)."""
    def waypoint(obs):
        pos, orient, c = fn(obs)
        return np.asarray(pos, dtype=np.float64) + offset, orient, c if closure is None else closure
    return waypoint


def _near_miss_offset(rng: np.random.Generator, cfg, height: float) -> np.ndarray:
    angle = rng.uniform(0.0, 2 * np.pi)
    r = rng.uniform(*cfg.near_miss_offset)
    return np.array([r * np.cos(angle), r * np.sin(angle), height])


def plan_phases(phases: list[Phase], cfg, rng: np.random.Generator, near_miss_height: float = 0.0) -> list[Phase]:
    """``phases`` with the planned near-misses (their point ``near_miss_height`` m above the descent's
    waypoint) and re-grasps inserted (drawn from ``rng``)."""
    out: list[Phase] = []
    for j, p in enumerate(phases):
        if p.name == "descend" and j >= 1 and rng.random() < getattr(cfg, "near_miss_prob", 0.0):
            off = _near_miss_offset(rng, cfg, near_miss_height)
            out.append(replace(p, name="miss_descend", waypoint=_shifted(p.waypoint, off)))
            nxt = phases[j + 1] if j + 1 < len(phases) else None
            if nxt is not None and nxt.name == "close":
                out.append(replace(nxt, name="miss_close", waypoint=_shifted(nxt.waypoint, off)))
                out.append(replace(nxt, name="reopen", waypoint=_shifted(nxt.waypoint, off, closure=0.0),
                                   hold=3, timeout=5))
            out.append(replace(phases[j - 1], name="reapproach"))
        out.append(p)
        if p.name == "close" and j >= 1 and rng.random() < getattr(cfg, "regrasp_prob", 0.0):
            none = np.zeros(3)
            out.append(replace(p, name="regrasp_open", waypoint=_shifted(p.waypoint, none, closure=0.0),
                               hold=3, timeout=5))
            out.append(replace(phases[j - 1], name="regrasp_descend"))
            out.append(replace(p, name="regrasp_close"))
        grasp = [q.name for q in phases[max(j - 3, 0) : j]]
        if p.name == "lift" and grasp == list(GRASP) and rng.random() < getattr(cfg, "drop_prob", 0.0):
            out.append(replace(p, name="drop_open", waypoint=_shifted(p.waypoint, np.zeros(3), closure=0.0),
                               hold=3, timeout=5, tol=1.0))
            out += [replace(q, name=f"drop_{q.name}") for q in phases[j - 3 : j]]
            out.append(replace(p, name="drop_lift"))
    return out


class VariedExpert:
    """``expert`` with the events of this module; ``act(obs) -> [20]``, ``done``, ``phase_name``, ``counts``.

    Construction plans the episode (inserts phases, draws closure timings) and resets ``expert`` with
    ``seed`` (its own noise), so build one per episode.
    """

    def __init__(self, expert: WaypointExpert, cfg, rng: np.random.Generator, seed: int | None = None,
                 near_miss_height: float = 0.0):
        self.expert, self.cfg, self.rng = expert, cfg, rng
        phases = plan_phases(expert.phases, cfg, rng, near_miss_height)
        self._early: dict[int, int] = {}  # holding phase index -> steps early
        self._late: dict[int, int] = {}  # holding phase index -> steps late
        prob = getattr(cfg, "closure_timing_prob", 0.0)
        for j, p in enumerate(phases):
            if 0 < p.hold < 1000 and p.name not in INSERTED and j >= 1 and rng.random() < prob:
                k = int(rng.integers(1, cfg.closure_shift + 1))
                if rng.random() < 0.5:
                    self._early[j] = k
                else:
                    self._late[j] = k
                    phases[j] = replace(p, hold=p.hold + k, timeout=p.timeout + k)
        expert.phases = phases
        expert.reset(seed=seed)
        self.counts = dict.fromkeys(EVENTS, 0)
        self._steps = 0
        self._entered = -1
        self._closure: float | None = None  # the last commanded closure

    @property
    def done(self) -> bool:
        return self.expert.done

    @property
    def phase_name(self) -> str:
        return self.expert.phase_name

    def act(self, obs: dict) -> np.ndarray:
        e, cfg = self.expert, self.cfg
        if not e.done:
            i, name = e.phase, e.phases[e.phase].name
            if (name in FREE_SPACE and self._steps % cfg.retarget_every == 0
                    and self.rng.random() < getattr(cfg, "retarget_prob", 0.0)):
                r = cfg.retarget_offset
                e.shift_target(self.rng.uniform(-1.0, 1.0, 3) * np.array([r, r, r / 2]))
                self.counts["retarget"] += 1
            k = self._early.get(i + 1)
            if k is not None and e.distance_to_target(obs) <= k * e.phases[i].max_step:
                e.advance()
                del self._early[i + 1]
                self.counts["closure_early"] += 1
        action = e.act(obs)
        i = min(e.phase, len(e.phases) - 1)
        if i != self._entered:
            self._entered, self._in_phase = i, 0
            name = e.phases[i].name
            if name == "miss_descend":
                self.counts["near_miss"] += 1
            elif name == "regrasp_open":
                self.counts["regrasp"] += 1
            elif name == "drop_open":
                self.counts["drop"] += 1
            if i in self._late:
                self.counts["closure_late"] += 1
        if i in self._late and self._in_phase < self._late[i] and self._closure is not None:
            action = close_hands(action, self._closure)
        else:
            self._closure = float(action[CLOSURE])
        self._in_phase += 1
        self._steps += 1
        return action


def total_counts(rows, events: tuple[str, ...] = EVENTS) -> dict[str, int]:
    """Counts of ``events`` summed over ``rows`` (dicts of event counts; missing events count 0)."""
    return {ev: int(sum(int(r.get(ev, 0)) for r in rows)) for ev in events}


__all__ = ["EVENTS", "FREE_SPACE", "VariedExpert", "check_variation", "plan_phases", "total_counts"]
