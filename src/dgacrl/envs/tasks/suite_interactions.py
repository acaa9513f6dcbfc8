"""Atomic interactions in the scenes of the task suite: ``open_drawer``, ``close_drawer``, ``pick_sock``
(Socks scene), ``press_button``, ``close_lid`` (Kitchen scene), ``open_door`` (Microwave scene).

Like the Box interactions (``interactions.py``) they are task-agnostic interactions of the human-video
corpus (paper, Sec. "Learning Representations from Human Videos") and the atomic instructions the
instruction proposer issues in those scenes during robot adaptation (``improve/proposer.py``,
``SCENE_INTERACTIONS``: the instruction strings here are exactly the ones it builds, e.g.
``scene_instruction("open", "drawer") == "open the drawer"``). Each reuses its suite task's scene and
randomization, with the initial state adjusted where the interaction needs it (the drawer shut for
``open_drawer``, the lid released and standing open for ``close_lid``), and has its own success criterion
read from the simulator state and a short time limit.
"""

from __future__ import annotations

from dataclasses import dataclass

from dgacrl.envs.embodiments.base import Embodiment
from dgacrl.envs.tasks.base import TaskStatus, in_contact
from dgacrl.envs.tasks.kitchen import BUTTON, LID, KitchenConfig, KitchenTask
from dgacrl.envs.tasks.microwave import HANDLE, MicrowaveConfig, MicrowaveTask
from dgacrl.envs.tasks.socks import SocksConfig, SocksTask


def _fraction(name: str, value: float) -> None:
    if not 0.0 < value <= 1.0:
        raise ValueError(f"{name} must be a fraction in (0, 1], got {name}={value}.")


# --- Socks scene: the drawer ---------------------------------------------------------------------
@dataclass(frozen=True)
class OpenDrawerConfig(SocksConfig):
    """Pull the shut drawer out to ``open_fraction`` of its travel (the socks lie where Socks puts them)."""

    start_opening: float = 0.0  # m out at the start (0: shut)
    open_fraction: float = 0.6  # of drawer_travel for success (the proposer's "open" threshold)

    def __post_init__(self) -> None:
        super().__post_init__()
        _fraction("open_fraction", self.open_fraction)
        if not 0.0 <= self.start_opening < self.open_fraction * self.drawer_travel:
            raise ValueError(f"Got {self.start_opening=}: it must lie in [0, open_fraction * drawer_travel = "
                             f"{self.open_fraction * self.drawer_travel:.3f}) m.")


class OpenDrawerTask(SocksTask):
    """Success: the drawer is out ≥ ``open_fraction`` of its travel. Subgoals: reach (the hand touches
    the drawer or it moved) → pull."""

    name = "open_drawer"
    instruction = "open the drawer"
    subgoals = ("reach", "pull")

    def __init__(self, cfg: OpenDrawerConfig = OpenDrawerConfig()):
        super().__init__(cfg)

    def reset(self, model, data, rng) -> None:
        super().reset(model, data, rng)  # socks sampled clear of the fully open drawer's footprint
        data.qpos[self._drawer_qadr] = self.cfg.start_opening
        data.qvel[self._drawer_dadr] = 0.0

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        if self.opening(data) >= c.open_fraction * c.drawer_travel:
            return TaskStatus(True, 2)
        moved = self.opening(data) > c.start_opening + 0.01
        return TaskStatus(False, int(moved or in_contact(model, data, self._drawer_id, embodiment.contact_geom_ids)))


@dataclass(frozen=True)
class CloseDrawerConfig(SocksConfig):
    """Push the open drawer shut (it starts open, as in Socks)."""



class CloseDrawerTask(SocksTask):
    """Success: the drawer is fully closed (within ``closed_tol``). Subgoals: reach → push."""

    name = "close_drawer"
    instruction = "close the drawer"
    subgoals = ("reach", "push")

    def __init__(self, cfg: CloseDrawerConfig = CloseDrawerConfig()):
        super().__init__(cfg)

    def reset(self, model, data, rng) -> None:
        super().reset(model, data, rng)
        self._start_opening = self.opening(data)

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        if self.drawer_closed(data):
            return TaskStatus(True, 2)
        moved = self.opening(data) < self._start_opening - 0.01
        return TaskStatus(False, int(moved or in_contact(model, data, self._drawer_id, embodiment.contact_geom_ids)))


# --- Socks scene: a sock -------------------------------------------------------------------------
@dataclass(frozen=True)
class PickSockConfig(SocksConfig):
    """Pick up a sock (either) and hold it ``lift_height`` above where it lay."""

    lift_height: float = 0.05  # m (the proposer's "pick" threshold)

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.lift_height <= 0:
            raise ValueError(f"lift_height must be > 0, got {self.lift_height=}.")


class PickSockTask(SocksTask):
    """Success: a sock is held (``sock_held``) with its centre ≥ ``lift_height`` above its start.
    Subgoals: reach/grasp → lift."""

    name = "pick_sock"
    instruction = "pick up the sock"
    subgoals = ("reach_grasp", "lift")

    def __init__(self, cfg: PickSockConfig = PickSockConfig()):
        super().__init__(cfg)

    def reset(self, model, data, rng) -> None:
        super().reset(model, data, rng)
        # the rest heights, from qpos (xpos is stale until the env's mj_forward)
        self._start_z = [float(data.qpos[model.jnt_qposadr[model.body_jntadr[i]] + 2]) for i in self._sock_ids]

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        held = [self.sock_held(model, data, embodiment, i) for i in range(2)]
        lifted = [float(data.xpos[s][2]) - z0 >= self.cfg.lift_height for s, z0 in zip(self._sock_ids, self._start_z)]
        if any(h and up for h, up in zip(held, lifted)):
            return TaskStatus(True, 2)
        return TaskStatus(False, int(any(held)))


# --- Kitchen scene: the cooker -------------------------------------------------------------------
@dataclass(frozen=True)
class PressButtonConfig(KitchenConfig):
    """Press the rice cooker's button until it releases the lid."""



class PressButtonTask(KitchenTask):
    """Success: the button went in ≥ ``press_depth`` and released the lid (``lid_released``).
    Subgoals: reach (the hand touches the button) → press."""

    name = "press_button"
    instruction = "press the button"
    subgoals = ("reach", "press")

    def __init__(self, cfg: PressButtonConfig = PressButtonConfig()):
        super().__init__(cfg)

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        if self.lid_released:
            return TaskStatus(True, 2)
        return TaskStatus(False, int(in_contact(model, data, self._ids[BUTTON], embodiment.contact_geom_ids)))


@dataclass(frozen=True)
class CloseLidConfig(KitchenConfig):
    """Close the rice cooker's lid, which starts released and standing open at ``start_angle``."""

    start_angle: float = 1.4  # rad (= hold_angle: where the released lid's spring switches off)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.open_angle <= self.start_angle < self.lid_range:
            raise ValueError(f"Got {self.start_angle=}: the lid must start open, in [open_angle={self.open_angle}, "
                             f"lid_range={self.lid_range}).")
        if not self.lid_stays_open(self.start_angle):
            raise ValueError(f"start_angle={self.start_angle} rad: the lid would fall shut by itself (friction holds "
                             f"it only above {self.min_open_angle:.3f} rad); raise start_angle.")


class CloseLidTask(KitchenTask):
    """Success: the lid is fully closed (angle < ``closed_angle``). Subgoals: reach → push (the lid is
    moving down)."""

    name = "close_lid"
    instruction = "close the lid"
    subgoals = ("reach", "push")

    def __init__(self, cfg: CloseLidConfig = CloseLidConfig()):
        super().__init__(cfg)

    def reset(self, model, data, rng) -> None:
        super().reset(model, data, rng)
        self.lid_released = True  # the latch is open: no spring, hinge friction holds the lid up
        self._set_lid_spring(model, "free")
        data.qpos[self._lid_qadr] = self.cfg.start_angle

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        c = self.cfg
        angle = self.lid_angle(data)
        if angle < c.closed_angle:
            return TaskStatus(True, 2)
        touching = in_contact(model, data, self._ids[LID], embodiment.contact_geom_ids)
        return TaskStatus(False, int(touching or angle < c.start_angle - 0.1))


# --- Microwave scene: the door -------------------------------------------------------------------
@dataclass(frozen=True)
class OpenDoorConfig(MicrowaveConfig):
    """Open the microwave's door past ``open_angle`` (it starts closed, as in Microwave)."""



class OpenDoorTask(MicrowaveTask):
    """Success: the door's hinge angle is ≥ ``open_angle``. Subgoals: reach (the hand touches the door
    or its tab, or the door moved) → open."""

    name = "open_door"
    instruction = "open the door"
    subgoals = ("reach", "open")

    def __init__(self, cfg: OpenDoorConfig = OpenDoorConfig()):
        super().__init__(cfg)

    def bind(self, model, data) -> None:
        super().bind(model, data)
        self._handle_id = model.body(HANDLE).id

    def evaluate(self, model, data, embodiment: Embodiment) -> TaskStatus:
        angle = self.door_angle(data)
        if angle >= self.cfg.open_angle:
            return TaskStatus(True, 2)
        return TaskStatus(False, int(angle > 0.05 or any(
            in_contact(model, data, b, embodiment.contact_geom_ids) for b in (self._door_id, self._handle_id))))


#: name -> (task class, config class) of the suite scenes' atomic interactions
SUITE_INTERACTIONS = {
    "open_drawer": (OpenDrawerTask, OpenDrawerConfig), "close_drawer": (CloseDrawerTask, CloseDrawerConfig),
    "pick_sock": (PickSockTask, PickSockConfig), "press_button": (PressButtonTask, PressButtonConfig),
    "close_lid": (CloseLidTask, CloseLidConfig), "open_door": (OpenDoorTask, OpenDoorConfig),
}
#: name -> (``improve.affordances.SCENE_INTERACTIONS`` entry, object category) it stands for; the instruction
#: is ``scene_instruction(*AFFORDANCE_OF[name])`` (checked in tests/test_suite_interactions.py)
AFFORDANCE_OF = {"open_drawer": ("open", "drawer"), "close_drawer": ("close", "drawer"), "pick_sock": ("pick", "sock"),
                 "press_button": ("press", "button"), "close_lid": ("close", "lid"), "open_door": ("open", "door")}
