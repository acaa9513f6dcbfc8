"""Waypoint state machines: the scripted demonstrators standing in for teleoperation.

An expert is a list of ``Phase``s. Each phase names a wrist waypoint (position, yaw of a top-down grasp
frame, closure) computed from the *observation* only (object tokens + wrist state), so the same expert
drives every embodiment through the embodiment-agnostic action. The commanded pose moves towards the
waypoint at a bounded speed; a phase ends when the measured wrist is within ``tol`` of its waypoint
(and at least ``hold`` steps have passed), or after ``timeout`` steps.

Noise (``noise`` ≥ 0, dimensionless, 0 = perfect): each phase's waypoint gets a persistent offset
(std ``noise * pos_std`` m in xy, half that in z; yaw std ``noise * yaw_std`` rad), every step a small
jitter, and phase durations vary — the errors of a human teleoperator, not of a broken controller.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from dgacrl import keys
from dgacrl.envs.embodiments.base import top_down_rotation
from dgacrl.geometry import matrix_from_rot6d_np, pack_action_np, pack_hand_np

#: waypoint function: observation -> (position [3], orientation, closure). The orientation is a yaw
#: (rad) of a top-down grasp frame, a full grasp-frame rotation matrix [3, 3] (side grasps, e.g. into a
#: microwave), or None to keep the current orientation.
WaypointFn = Callable[[dict], tuple[np.ndarray, "float | np.ndarray | None", float]]
#: largest commanded rotation per control step (rad)
MAX_TURN = 0.25


@dataclass(frozen=True)
class Phase:
    name: str
    waypoint: WaypointFn
    tol: float = 0.012  # m
    hold: int = 0  # minimum steps in the phase
    timeout: int = 40  # steps
    max_step: float = 0.03  # m of commanded motion per control step
    noisy: bool = True  # apply the persistent waypoint offset
    group: str | None = None  # phases of one group share their offset (e.g. descend and close)
    yaw_tol: float | None = None  # rad; if set, the phase also waits for the measured yaw to reach its own


@dataclass(frozen=True)
class NoiseModel:
    pos_std: float = 0.02  # m per unit noise, persistent per phase
    jitter_std: float = 0.004  # m per unit noise, per step
    yaw_std: float = 0.25  # rad per unit noise
    hold_jitter: int = 2  # ± steps per unit noise


def token_pose(obs: dict, index: int) -> tuple[np.ndarray, float]:
    """Position [3] and yaw (rad) of object token ``index`` (from its continuous-6D orientation)."""
    tok = np.asarray(obs[keys.TOKENS][index], dtype=np.float64)
    return tok[0:3].copy(), float(np.arctan2(tok[4], tok[3]))


def grasp_yaw(object_yaw: float, symmetry: float = np.pi / 2, reference: float = 0.0) -> float:
    """The yaw among ``object_yaw + k * symmetry`` closest to ``reference`` (a symmetric object)."""
    k = np.round((reference - object_yaw) / symmetry)
    return float(object_yaw + k * symmetry)


class WaypointExpert:
    """Runs ``phases`` in order; ``act(obs) -> [20]`` action. ``reset()`` starts a new episode."""

    def __init__(self, phases: list[Phase], noise: float = 0.0, seed: int | None = None,
                 noise_model: NoiseModel = NoiseModel()):
        if noise < 0:
            raise ValueError(f"noise must be >= 0, got {noise=}")
        self.phases, self.noise, self.noise_model = phases, float(noise), noise_model
        self.rng = np.random.default_rng(seed)
        self.reset()

    def reset(self, seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        n, nm = self.noise, self.noise_model
        groups: dict[str, tuple[np.ndarray, float]] = {}
        for p in self.phases:
            if (p.group or p.name) not in groups:
                groups[p.group or p.name] = (
                    self.rng.normal(0, n * nm.pos_std, 3) * np.array([1.0, 1.0, 0.5]),
                    float(self.rng.normal(0, n * nm.yaw_std)))
        self._offsets = [groups[p.group or p.name] if p.noisy else (np.zeros(3), 0.0) for p in self.phases]
        self._holds = [max(0, p.hold + int(self.rng.integers(-nm.hold_jitter, nm.hold_jitter + 1) * min(n, 1.0)))
                       for p in self.phases]
        self.phase = 0
        self._steps_in_phase = 0
        self._cmd_pos: np.ndarray | None = None
        self._cmd_yaw = 0.0
        self._cmd_rot: np.ndarray | None = None  # set while commanding a non-top-down orientation

    @property
    def done(self) -> bool:
        return self.phase >= len(self.phases)

    @property
    def phase_name(self) -> str:
        return self.phases[min(self.phase, len(self.phases) - 1)].name

    def shift_target(self, offset: np.ndarray) -> None:
        """Move the current phase's waypoint by ``offset`` [3] (m) for the rest of the phase (re-targeting)."""
        if not self.done:
            pos, yaw = self._offsets[self.phase]
            self._offsets[self.phase] = (pos + np.asarray(offset, dtype=np.float64), yaw)

    def start_at(self, phase: str) -> None:
        """Go to the phase named ``phase`` now (resuming the expert in the middle of a task); ``ValueError`` if
        it has no such phase."""
        names = [p.name for p in self.phases]
        if phase not in names:
            raise ValueError(f"no phase {phase!r}; the phases are {names}")
        self.phase = names.index(phase)
        self._steps_in_phase = 0

    def advance(self) -> None:
        """End the current phase now (the next ``act`` runs the next phase)."""
        if not self.done:
            self.phase += 1
            self._steps_in_phase = 0

    def distance_to_target(self, obs: dict) -> float:
        """Distance (m) of the measured wrist to the current phase's waypoint."""
        target, _, _ = self._target(obs, min(self.phase, len(self.phases) - 1))
        return float(np.linalg.norm(np.asarray(obs[keys.WRIST][:3], dtype=np.float64) - target))

    def act(self, obs: dict) -> np.ndarray:
        wrist = np.asarray(obs[keys.WRIST], dtype=np.float64)
        if self._cmd_pos is None:
            self._cmd_pos = wrist[0:3].copy()
            self._cmd_yaw = float(np.arctan2(wrist[4], wrist[3]))
        phase = self.phases[min(self.phase, len(self.phases) - 1)]
        target, orient, closure = self._target(obs, min(self.phase, len(self.phases) - 1))
        # Phase transition on the measured wrist.
        if not self.done:
            self._steps_in_phase += 1
            reached = np.linalg.norm(wrist[0:3] - target) < phase.tol
            if phase.yaw_tol is not None:
                reached = reached and _angle_to(orient, wrist) < phase.yaw_tol
            if (reached and self._steps_in_phase >= self._holds[self.phase]) or \
                    self._steps_in_phase >= phase.timeout:
                self.phase += 1
                self._steps_in_phase = 0
        # Bounded-speed command towards the waypoint (+ per-step jitter).
        delta = target - self._cmd_pos
        dist = np.linalg.norm(delta)
        if dist > phase.max_step:
            delta *= phase.max_step / dist
        self._cmd_pos = self._cmd_pos + delta
        jitter = self.rng.normal(0, self.noise * self.noise_model.jitter_std, 3)
        hand = pack_hand_np(self._cmd_pos + jitter, self._turn(orient), closure)
        return pack_action_np([hand]).astype(np.float32)

    def _turn(self, orient: "float | np.ndarray") -> np.ndarray:
        """Step the commanded orientation towards ``orient`` (a top-down yaw or a rotation [3, 3]) by at
        most ``MAX_TURN`` rad; returns the commanded rotation [3, 3]."""
        if np.ndim(orient) == 0 and self._cmd_rot is None:  # top-down: turn about world z
            self._cmd_yaw += np.clip(_wrap(float(orient) - self._cmd_yaw), -MAX_TURN, MAX_TURN)
            return top_down_rotation(self._cmd_yaw)
        current = top_down_rotation(self._cmd_yaw) if self._cmd_rot is None else self._cmd_rot
        target = top_down_rotation(float(orient)) if np.ndim(orient) == 0 else np.asarray(orient, float)
        rel = Rotation.from_matrix(target @ current.T).as_rotvec()
        angle = float(np.linalg.norm(rel))
        step = rel if angle <= MAX_TURN else rel * (MAX_TURN / angle)
        rot = Rotation.from_rotvec(step).as_matrix() @ current
        if np.ndim(orient) == 0 and angle <= MAX_TURN:  # back to top-down: resume the yaw path
            self._cmd_rot, self._cmd_yaw = None, float(orient)
            return top_down_rotation(self._cmd_yaw)
        self._cmd_rot = rot
        return rot

    def _target(self, obs: dict, i: int) -> tuple[np.ndarray, float, float]:
        pos, orient, closure = self.phases[i].waypoint(obs)
        off_pos, off_yaw = self._offsets[i]
        if orient is None:
            orient = self._cmd_yaw if self._cmd_rot is None else self._cmd_rot
        elif np.ndim(orient) == 0:
            orient = float(orient) + off_yaw
        else:  # the persistent yaw offset turns a full rotation about world z
            orient = Rotation.from_rotvec([0.0, 0.0, off_yaw]).as_matrix() @ np.asarray(orient, float)
        return np.asarray(pos, dtype=np.float64) + off_pos, orient, closure


def _angle_to(orient: "float | np.ndarray", wrist: np.ndarray) -> float:
    """Angle (rad) between a target orientation (top-down yaw or rotation [3, 3]) and the measured one."""
    if np.ndim(orient) == 0:
        return abs(_wrap(float(orient) - float(np.arctan2(wrist[4], wrist[3]))))
    measured = matrix_from_rot6d_np(wrist[3:9])
    return float(np.linalg.norm(Rotation.from_matrix(np.asarray(orient) @ measured.T).as_rotvec()))


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)
