"""Atomic interactions in the Box scene: ``push``, ``lift``, ``move``, ``push_box``.

They are the task-agnostic interactions of the human-video corpus (paper, Sec. "Learning Representations
from Human Videos") and the atomic instructions an instruction proposer issues during robot adaptation.
Each reuses ``BoxTask``'s scene and randomization (a cube and an open box on the table) and adds
free-space constraints so the instructed interaction is feasible.

Directions and regions are in the world (= robot base) frame, as seen from the base looking along +x:
``forward`` = +x (away from the base), ``back`` = −x, ``left`` = +y, ``right`` = −y.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.tasks.base import TaskStatus, in_contact
from dgacrl.envs.tasks.box import CONTAINER, BoxConfig, BoxTask

#: unit push directions (xy, world frame) and their instruction phrases
DIRECTIONS: dict[str, tuple[float, float]] = {"left": (0.0, 1.0), "right": (0.0, -1.0),
                                              "forward": (1.0, 0.0), "back": (-1.0, 0.0)}
DIRECTION_PHRASES = {"left": "to the left", "right": "to the right", "forward": "forward", "back": "back"}
#: target regions of ``move`` (centre xy on the table) and their instruction phrases
REGIONS: dict[str, tuple[float, float]] = {"left": (0.49, 0.2), "right": (0.49, -0.2), "forward": (0.6, 0.0),
                                           "back": (0.38, 0.0), "center": (0.49, 0.0)}
REGION_PHRASES = {"left": "to the left", "right": "to the right", "forward": "to the front",
                  "back": "to the back", "center": "to the middle"}


def _check_choice(kind: str, value: str, choices: dict) -> None:
    if value not in choices:
        raise ValueError(f"Unknown {kind}={value!r}; choose one of {sorted(choices)}.")


def segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    """Distance from point ``p`` to the segment ``a``–``b`` (xy ``[2]`` each)."""
    ab = b - a
    s = np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-12), 0.0, 1.0)
    return float(np.linalg.norm(p - (a + s * ab)))


def _in_reach(*points: np.ndarray, reach: tuple[tuple[float, float], tuple[float, float]]) -> bool:
    """Whether every xy point lies in ``reach = ((x_lo, x_hi), (y_lo, y_hi))``."""
    (x0, x1), (y0, y1) = reach
    return all(x0 <= p[0] <= x1 and y0 <= p[1] <= y1 for p in points)


def _displacement(start: np.ndarray, now: np.ndarray, direction: np.ndarray) -> tuple[float, float]:
    """(along, |across|) components of the xy displacement ``now - start`` w.r.t. ``direction``."""
    d = now[:2] - start
    along = float(d @ direction)
    return along, float(abs(d[0] * direction[1] - d[1] * direction[0]))


class InteractionTask(BoxTask):
    """Base of the atomic interactions: the Box scene plus the geometry the constraints need."""

    @property
    def box_radius(self) -> float:
        """Radius (m) of the box's footprint (half-diagonal of its outer walls)."""
        return float(np.sqrt(2.0) * (self.cfg.box_inner_half + self.cfg.box_wall))

    def touching(self, model, data, embodiment: Embodiment, body_id: int) -> bool:
        return in_contact(model, data, body_id, embodiment.contact_geom_ids)


# --- push the cube -------------------------------------------------------------------------------
@dataclass(frozen=True)
class PushConfig(BoxConfig):
    """Push the cube ``distance`` along ``direction``; success once it moved ``min_displacement``."""

    direction: str = "left"
    distance: float = 0.10  # m the instruction asks for (the expert's push)
    min_displacement: float = 0.06  # m along the direction for success
    max_lift: float = 0.015  # m above its rest height the cube may ever rise ("not lifted")
    clearance: float = 0.04  # m of free space between the push path and the box
    #: xy region ((x_lo, x_hi), (y_lo, y_hi)) holding the hand's whole push path and the cube's end: a
    #: Panda pushing low near its base or at full reach loses its wrist orientation
    reach: tuple[tuple[float, float], tuple[float, float]] = ((0.34, 0.70), (-0.32, 0.32))

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_choice("direction", self.direction, DIRECTIONS)


class PushTask(InteractionTask):
    """Success: the cube moved ≥ ``min_displacement`` along the direction (and no more across it than
    along it), was never lifted, and rests untouched (the push is over). Subgoals: reach → push."""

    name = "push"
    subgoals = ("reach", "push")

    def __init__(self, cfg: PushConfig = PushConfig()):
        super().__init__(cfg)
        self.direction = np.array(DIRECTIONS[cfg.direction])
        self.instruction = f"push the cube {DIRECTION_PHRASES[cfg.direction]}"

    def layout_ok(self, p_obj, p_box) -> bool:
        c = self.cfg
        end = p_obj + self.direction * c.distance
        path = (p_obj - self.direction * 0.08, end + self.direction * 0.04)  # hand behind → cube's end
        return (super().layout_ok(p_obj, p_box) and _in_reach(*path, reach=c.reach)
                and segment_distance(p_box, *path) >= self.box_radius + c.object_half + c.clearance)

    def reset(self, model, data, rng) -> None:
        super().reset(model, data, rng)
        self._max_height = self.cfg.object_half

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        p = data.xpos[self._obj_id]
        self._max_height = max(self._max_height, float(p[2]))
        along, across = _displacement(self.object_start, p, self.direction)
        never_lifted = self._max_height <= c.object_half + c.max_lift
        touching = self.touching(model, data, embodiment, self._obj_id)
        if (along >= c.min_displacement and across <= along and never_lifted and not touching
                and self.speed(data) < c.rest_speed):
            return TaskStatus(True, 2)
        if along > 0.01 or touching:
            return TaskStatus(False, 1)
        return TaskStatus(False, 0)


# --- lift the cube -------------------------------------------------------------------------------
@dataclass(frozen=True)
class LiftConfig(BoxConfig):
    """Lift the cube ``height`` above the table and hold it there ``hold_time`` seconds."""

    height: float = 0.08  # m of the cube's bottom above the table
    hold_time: float = 0.5  # s held at that height (5 control steps at 10 Hz)


class LiftTask(InteractionTask):
    """Success: the cube is held with its bottom ≥ ``height`` above the table for ``hold_time``
    (simulated time, so repeated ``evaluate`` calls at one instant do not count twice).
    Subgoals: reach/grasp → lift → hold."""

    name = "lift"
    subgoals = ("reach_grasp", "lift", "hold")

    def __init__(self, cfg: LiftConfig = LiftConfig()):
        super().__init__(cfg)
        self.instruction = "lift the cube"

    def reset(self, model, data, rng) -> None:
        super().reset(model, data, rng)
        self._high_since: float | None = None

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        bottom = float(data.xpos[self._obj_id][2]) - c.object_half
        held = self.held(model, data, embodiment)
        if held and bottom >= c.height:
            if self._high_since is None:
                self._high_since = float(data.time)
            if data.time - self._high_since >= c.hold_time - 1e-9:
                return TaskStatus(True, 3)
            return TaskStatus(False, 2)
        self._high_since = None
        return TaskStatus(False, 1 if held and bottom > 0.02 else 0)


# --- move the cube to a region -------------------------------------------------------------------
@dataclass(frozen=True)
class MoveConfig(BoxConfig):
    """Pick the cube and place it in ``region`` (a free spot on the table)."""

    region: str = "left"
    tolerance: float = 0.05  # m from the region centre for success
    min_travel: float = 0.12  # m between the cube's start and the region centre
    clearance: float = 0.03  # m of free table between the box and the region

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_choice("region", self.region, REGIONS)


class MoveTask(InteractionTask):
    """Success: the cube rests on the table within ``tolerance`` of the region centre, released.
    Subgoals: reach/grasp → transport (held, lifted) → place (over the region, held or on the table)."""

    name = "move"
    subgoals = ("reach_grasp", "transport", "place")

    def __init__(self, cfg: MoveConfig = MoveConfig()):
        super().__init__(cfg)
        self.target = np.array(REGIONS[cfg.region])
        self.instruction = f"move the cube {REGION_PHRASES[cfg.region]}"

    def layout_ok(self, p_obj, p_box) -> bool:
        c = self.cfg
        free = self.box_radius + c.object_half + c.tolerance + c.clearance
        return (super().layout_ok(p_obj, p_box) and np.linalg.norm(p_obj - self.target) >= c.min_travel
                and np.linalg.norm(p_box - self.target) >= free)

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        p = data.xpos[self._obj_id]
        near = float(np.linalg.norm(p[:2] - self.target)) <= c.tolerance
        on_table = p[2] < c.object_half + 0.01
        held = self.held(model, data, embodiment)
        if near and on_table and self.speed(data) < c.rest_speed and not self.touching(
                model, data, embodiment, self._obj_id):
            return TaskStatus(True, 3)
        if near and (held or on_table):
            return TaskStatus(False, 2)
        if held and p[2] > c.object_half + 0.02:
            return TaskStatus(False, 1)
        return TaskStatus(False, 0)


# --- push the box --------------------------------------------------------------------------------
@dataclass(frozen=True)
class PushBoxConfig(BoxConfig):
    """Push the box ``distance`` along ``direction``; success once it moved ``min_displacement``."""

    direction: str = "left"
    distance: float = 0.10
    min_displacement: float = 0.06
    clearance: float = 0.04  # m of free space between the box's path and the cube
    reach: tuple[tuple[float, float], tuple[float, float]] = ((0.34, 0.70), (-0.32, 0.32))  # see PushConfig

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_choice("direction", self.direction, DIRECTIONS)


class PushBoxTask(InteractionTask):
    """Success: the box moved ≥ ``min_displacement`` along the direction (no more across it than
    along it) and rests untouched. Subgoals: reach (the box) → push."""

    name = "push_box"
    subgoals = ("reach", "push")

    def __init__(self, cfg: PushBoxConfig = PushBoxConfig()):
        super().__init__(cfg)
        self.direction = np.array(DIRECTIONS[cfg.direction])
        self.instruction = f"push the box {DIRECTION_PHRASES[cfg.direction]}"

    def layout_ok(self, p_obj, p_box) -> bool:
        c = self.cfg
        end = p_box + self.direction * c.distance
        path = (p_box - self.direction * (self.box_radius + 0.04), end + self.direction * 0.03)
        return (super().layout_ok(p_obj, p_box) and _in_reach(path[0], end, reach=c.reach)
                and segment_distance(p_obj, *path) >= self.box_radius + c.object_half + c.clearance)

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        along, across = _displacement(self.box_start, data.xpos[self._box_id], self.direction)
        touching = self.touching(model, data, embodiment, self._box_id)
        if along >= c.min_displacement and across <= along and not touching and self.speed(
                data, CONTAINER) < c.rest_speed:
            return TaskStatus(True, 2)
        if along > 0.01 or touching:
            return TaskStatus(False, 1)
        return TaskStatus(False, 0)


INTERACTIONS = {"push": (PushTask, PushConfig), "lift": (LiftTask, LiftConfig), "move": (MoveTask, MoveConfig),
                "push_box": (PushBoxTask, PushBoxConfig)}
#: the instruction parameter of each interaction and its choices (None: no parameter)
PARAMETERS: dict[str, tuple[str, tuple[str, ...]] | None] = {
    "push": ("direction", tuple(DIRECTIONS)), "lift": None, "move": ("region", tuple(REGIONS)),
    "push_box": ("direction", tuple(DIRECTIONS)),
}
