"""The control strategy of autonomous adaptation (paper, Appendix "Control Strategy for Autonomous Robot
Adaptation"): an open-loop, collision-avoiding pre-contact motion to the proposed contact target, then the
frozen human-pretrained policy for the post-contact trajectory, with the gripper smoothly adjusted.

Pre-contact (planned once, from the first observation and the ``ContactTarget``; it never re-reads the
scene): rise to a safe height above every object (skipped when already above it) → over to above the
contact at that height, turning to the contact yaw on the way and waiting there until the measured yaw
is within ``yaw_tol`` (a Panda turns its wrist at ~0.1 rad per step) → straight down to the contact. It is run by the
waypoint machinery of the scripted experts (``experts/waypoints.py``: bounded speed per control step,
bounded yaw rate, a phase ends when the measured wrist is within its tolerance or on a timeout) through
the embodiment-agnostic action, so it drives any embodiment. It carries the action variation of
``experts/variation.py`` (mid-phase re-targeting of rise/over, near-miss descents that stop above every
object and retry), so the robot's episodes, too, hold actions the history does not predict.

Post-contact: a ``PolicyActor`` (receding horizon) conditioned on the proposal's instruction; its live
history holds the pre-contact frames. The commanded closure is low-passed (``GripperFilter``).

Gripper exploration (``GripperExploration``; not in the paper, docs/deviations.md): in the policy phase the
robot now and then commands the opposite closure for a few steps (opens what it holds, closes beside what
it approaches) and then hands the gripper back to the policy. The policy's history always predicts its own
closure, so without these events f never sees the closure command decide whether an object follows the
hand, and DGAC's candidates differ in exactly that (docs/results.md, "What the closure decides"). Measured:
too few of the flips come while the policy holds something to change f; off by default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dgacrl import keys
from dgacrl.experts.variation import EVENTS, VariedExpert
from dgacrl.experts.waypoints import Phase, WaypointExpert
from dgacrl.geometry import CLOSURE, close_hands
from dgacrl.improve.affordances import ContactTarget, scene_objects


@dataclass(frozen=True)
class PreContactConfig:
    """Speeds (m per control step at 10 Hz), heights and tolerances (m) of the pre-contact motion."""

    clearance: float = 0.08  # safe height = tallest object's top + clearance
    hover: float = 0.10  # ... and at least this far above the contact
    travel_step: float = 0.035  # m per step rising and travelling (the experts' approach speed)
    descend_step: float = 0.02  # m per step descending to the contact
    travel_tol: float = 0.015
    contact_tol: float = 0.008  # the measured wrist within this of the contact ends pre-contact
    yaw_tol: float = 0.1  # rad; the hand turns to the contact yaw above the contact, before descending
    travel_timeout: int = 40  # steps
    descend_timeout: int = 25
    # Action variation the history does not predict (experts/variation.py; 0 disables an event):
    retarget_prob: float = 0.2  # per chunk of rise/over: the waypoint moves for the rest of the phase
    retarget_offset: float = 0.03  # m, the move ~ U(±r) in x, y and U(±r/2) in z
    retarget_every: int = 5  # steps per chunk
    near_miss_prob: float = 0.15  # the descent first aims off target, stops short, goes back over, retries
    near_miss_offset: tuple[float, float] = (0.02, 0.04)  # m, how far off in xy
    near_miss_clearance: float = 0.04  # m above the tallest object where the missed descent stops

    def __post_init__(self) -> None:
        from dgacrl.experts.variation import check_variation

        for name in ("clearance", "hover", "travel_step", "descend_step", "travel_tol", "contact_tol", "yaw_tol"):
            if getattr(self, name) <= 0:
                raise ValueError(f"PreContactConfig.{name} must be > 0, got {getattr(self, name)}.")
        if self.travel_timeout < 1 or self.descend_timeout < 1:
            raise ValueError("PreContactConfig timeouts must be >= 1 step.")
        if self.near_miss_clearance < 0:
            raise ValueError(f"PreContactConfig.near_miss_clearance must be >= 0 m, got {self.near_miss_clearance}.")
        check_variation(self, "PreContactConfig")


def safe_height(obs: dict, contact: ContactTarget, cfg: PreContactConfig = PreContactConfig()) -> float:
    """Travel height (m): above every object's top by ``clearance`` and the contact by ``hover``."""
    tops = [o.top for o in scene_objects(obs)] or [0.0]
    return float(max(max(tops) + cfg.clearance, contact.position[2] + cfg.hover))


def near_miss_height(obs: dict, contact: ContactTarget, cfg: PreContactConfig = PreContactConfig()) -> float:
    """Height (m) above the contact where a missed descent stops: ``near_miss_clearance`` above the
    tallest object, so the miss never touches anything."""
    tops = [o.top for o in scene_objects(obs)] or [0.0]
    return float(max(max(tops) + cfg.near_miss_clearance - contact.position[2], 0.0))


def pre_contact_phases(obs: dict, contact: ContactTarget, cfg: PreContactConfig = PreContactConfig()
                       ) -> list[Phase]:
    """The phases rise → over → descend, fixed from ``obs`` (the first frame) and ``contact``."""
    wrist = np.asarray(obs[keys.WRIST][:3], dtype=np.float64)
    z = safe_height(obs, contact, cfg)
    target = np.asarray(contact.position, dtype=np.float64)
    above = np.array([target[0], target[1], z])
    closure, yaw = float(contact.closure), float(contact.yaw)
    phases = []
    if wrist[2] < z - cfg.travel_tol:  # below the safe height: straight up first
        up = np.array([wrist[0], wrist[1], z])
        phases.append(Phase("rise", lambda o: (up, None, closure), tol=cfg.travel_tol,
                            timeout=cfg.travel_timeout, max_step=cfg.travel_step, noisy=False))
    phases.append(Phase("over", lambda o: (above, yaw, closure), tol=cfg.travel_tol, timeout=cfg.travel_timeout,
                        max_step=cfg.travel_step, noisy=False, yaw_tol=cfg.yaw_tol))
    phases.append(Phase("descend", lambda o: (target, yaw, closure), tol=cfg.contact_tol,
                        timeout=cfg.descend_timeout, max_step=cfg.descend_step, noisy=False))
    return phases


class GripperFilter:
    """First-order low-pass of the commanded closure: ``c_t = c_{t-1} + alpha (u_t - c_{t-1})``, clipped
    to [0, 1]; ``alpha`` = 1 passes the policy's closure through. Starts at the closure at contact."""

    def __init__(self, alpha: float = 0.5, initial: float = 0.0):
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"gripper alpha must be in (0, 1], got {alpha}.")
        self.alpha, self.value = float(alpha), float(initial)

    def __call__(self, closure: float) -> float:
        self.value = float(np.clip(self.value + self.alpha * (float(closure) - self.value), 0.0, 1.0))
        return self.value


#: the events an adaptation episode records: the pre-contact motion's and the policy phase's gripper flips
ADAPTATION_EVENTS = EVENTS + ("gripper_flip",)


@dataclass(frozen=True)
class GripperExploration:
    """Closure flips of the policy phase: each policy step, with probability ``prob`` (if none is running),
    the commanded closure becomes ``1 - c`` for k ~ U{``steps[0]``..``steps[1]``} steps."""

    prob: float = 0.0
    steps: tuple[int, int] = (3, 8)

    def __post_init__(self) -> None:
        if not 0.0 <= self.prob <= 1.0:
            raise ValueError(f"gripper exploration prob must be a probability in [0, 1] (0 disables it), "
                             f"got {self.prob}.")
        lo_hi = tuple(self.steps)
        if len(lo_hi) != 2 or not 1 <= lo_hi[0] <= lo_hi[1]:
            raise ValueError(f"gripper exploration steps must be [lo, hi] with 1 <= lo <= hi, got {list(lo_hi)}.")


class AdaptationController:
    """``act(obs) -> [20]``: the pre-contact motion to ``contact``, then ``actor`` (a ``PolicyActor``, or
    None to stop after pre-contact) with its closure low-passed by ``GripperFilter(gripper_alpha)``.

    The pre-contact motion carries the action variation of ``cfg`` (re-targeting, near-misses; drawn from
    ``default_rng(variation_seed)``, counts in ``variation``). One instance per episode. After the
    hand-over, ``handover_step`` is the first policy step and ``contact_error`` the measured wrist's
    distance (m) to the contact at that moment. ``explore``: the policy phase's gripper exploration (module
    docstring; drawn from ``default_rng([variation_seed, 1])``), its events counted as ``gripper_flip``.
    """

    def __init__(self, contact: ContactTarget, actor=None, cfg: PreContactConfig = PreContactConfig(),
                 gripper_alpha: float = 0.5, variation_seed: int = 0,
                 explore: GripperExploration = GripperExploration()):
        self.contact, self.actor, self.cfg, self.variation_seed = contact, actor, cfg, int(variation_seed)
        self.explore = explore
        self.gripper = GripperFilter(gripper_alpha, initial=contact.closure)
        self._explore_rng = np.random.default_rng([self.variation_seed, 1])
        self._flip_left, self.flips = 0, 0
        self.expert: VariedExpert | None = None
        self.steps = 0
        self.handover_step: int | None = None
        self.contact_error: float | None = None

    @property
    def pre_contact_done(self) -> bool:
        return self.expert is not None and self.expert.done

    @property
    def phase(self) -> str:
        if self.handover_step is not None:
            return "policy"
        return "pre_contact" if self.expert is None else self.expert.phase_name

    def reset(self) -> None:
        self.expert, self.steps, self.handover_step, self.contact_error = None, 0, None, None
        self.gripper.value = float(self.contact.closure)
        self._explore_rng = np.random.default_rng([self.variation_seed, 1])
        self._flip_left, self.flips = 0, 0
        if self.actor is not None:
            self.actor.reset()

    @property
    def variation(self) -> dict[str, int]:
        """The action variation events of this episode: the pre-contact motion's and ``gripper_flip``."""
        counts = dict(self.expert.counts) if self.expert is not None else dict.fromkeys(EVENTS, 0)
        return {**counts, "gripper_flip": self.flips}

    def _explored(self, closure: float) -> float:
        """The policy's commanded ``closure``, flipped while a gripper exploration event runs."""
        if self._flip_left == 0 and self.explore.prob > 0 and self._explore_rng.random() < self.explore.prob:
            lo, hi = self.explore.steps
            self._flip_left = int(self._explore_rng.integers(lo, hi + 1))
            self.flips += 1
        if self._flip_left > 0:
            self._flip_left -= 1
            return 1.0 - closure
        return closure

    def act(self, obs: dict) -> np.ndarray:
        if self.expert is None:
            planned = WaypointExpert(pre_contact_phases(obs, self.contact, self.cfg))
            self.expert = VariedExpert(planned, self.cfg, np.random.default_rng(self.variation_seed),
                                       near_miss_height=near_miss_height(obs, self.contact, self.cfg))
        if not self.expert.done:
            action = self.expert.act(obs)
            if self.actor is not None:
                self.actor.history.push(obs)  # the policy's window sees the pre-contact frames
        else:
            if self.actor is None:
                raise RuntimeError("Pre-contact is done and there is no policy to hand over to.")
            if self.handover_step is None:
                self.handover_step = self.steps
                wrist = np.asarray(obs[keys.WRIST][:3], dtype=np.float64)
                self.contact_error = float(np.linalg.norm(wrist - self.contact.position))
            action = np.array(self.actor.act(obs), dtype=np.float32)
            action = close_hands(action, self.gripper(self._explored(float(action[CLOSURE]))))
        self.steps += 1
        return action
