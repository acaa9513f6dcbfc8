"""Scripted expert for Sweep: grasp the brush's handle top-down → lift and turn the head parallel to the
dustpan's entry → up to ``MAX_STROKES`` strokes along the dustpan axis (each from behind the objects
still outside, stopping as soon as every object is in) → lift it off (backing off low would drag
objects out again) → carry it in front of the dustpan → put it down on the table → release → retreat.

Reads only the observation: token 0 = brush, token 1 = dustpan, tokens 2.. = objects (a masked-out
token, ``TOKEN_MASK`` False, is an object not in this episode), and the wrist state. A stroke with nothing left to
sweep holds the measured wrist, so it ends at once: the expert neither sweeps on after the last object
is in nor puts the brush down before.
"""

from __future__ import annotations

import numpy as np

from dgacrl import keys
from dgacrl.envs.tasks.sweep import MAX_OBJECTS, SweepConfig, from_pan, to_pan
from dgacrl.experts.waypoints import Phase, WaypointExpert, grasp_yaw, token_pose

BRUSH, PAN, FIRST_OBJECT = 0, 1, 2
MAX_STROKES = 3


def _wrap_pi(angle: float) -> float:
    """Angle modulo π into [-π/2, π/2) (the brush head is symmetric under a half turn)."""
    return float((angle + np.pi / 2) % np.pi - np.pi / 2)


class SweepExpert(WaypointExpert):
    """Teleoperation surrogate for Sweep, for any embodiment.

    Heights (m, of the brush head's bottom above the table): ``carry`` while moving between strokes,
    ``sweep`` while stroking; ``standoff`` is the gap left behind the rearmost object at a stroke's
    start, ``penetration`` how far past the entry edge the head's front face goes; ``speed`` and
    ``move_step`` (m per step) bound stroking and carrying. While the brush is held, waypoints are
    targets for the *brush* (its token: the head's bottom centre) and become wrist targets through the
    measured wrist-to-brush offset, so a brush that slipped in a compliant grasp is still swept at the
    right height.
    """

    def __init__(self, noise: float = 0.0, seed: int | None = None, cfg: SweepConfig = SweepConfig(),
                 hover: float = 0.08, carry: float = 0.045, sweep: float = 0.008, standoff: float = 0.025,
                 penetration: float = 0.04, speed: float = 0.012, move_step: float = 0.015,
                 min_clearance: float = 0.004, set_down_gap: float = 0.03):
        self.cfg = cfg
        self.min_clearance, self.set_down_gap = min_clearance, set_down_gap
        self.carry, self.sweep, self.standoff, self.penetration = carry, sweep, standoff, penetration
        self.memo: dict = {}
        phases = [
            Phase("approach", lambda o: (self._handle(o) + [0, 0, hover], self._grasp_yaw(o), 0.0),
                  tol=0.015, timeout=40, max_step=0.035, group="grasp"),
            Phase("descend", lambda o: (self._handle(o), self._grasp_yaw(o), 0.0),
                  tol=0.006, timeout=20, max_step=0.02, group="grasp"),
            Phase("close", lambda o: (self._handle(o), None, 1.0), tol=1.0, hold=5, timeout=8, group="grasp"),
            Phase("lift", lambda o: (self._hold(o, self._brush_at(o, "lift", carry)), self._sweep_yaw(o), 1.0),
                  tol=0.015, timeout=25, max_step=move_step, noisy=False, yaw_tol=0.06),
        ]
        for k in range(MAX_STROKES):
            group = f"stroke{k}"
            if k > 0:
                phases.append(Phase(f"raise{k}", self._planned(k, lambda o, k=k: self._brush_at(o, f"raise{k}", carry)),
                                    tol=0.015, timeout=20, max_step=move_step, noisy=False))
            phases += [
                Phase(f"behind{k}", self._planned(k, lambda o, k=k: self._stroke_point(k, "start", carry)),
                      tol=0.012, timeout=40, max_step=move_step, group=group),
                Phase(f"lower{k}", self._planned(k, lambda o, k=k: self._stroke_point(k, "start", sweep)),
                      tol=0.008, timeout=15, max_step=0.012, group=group),
                Phase(f"stroke{k}", self._planned(k, lambda o, k=k: self._stroke_point(k, "end", sweep), stop=True),
                      tol=0.01, timeout=60, max_step=speed, group=group),
                # hold the brush where the stroke left it (noise-free: a persistent offset added to a
                # target that follows the measured brush would creep it on into the dustpan)
                Phase(f"settle{k}", self._planned(k, lambda o, k=k: self._brush_memo(o, f"settle{k}")), tol=1.0,
                      hold=3, timeout=4, noisy=False),
            ]
        phases += [
            Phase("lift_off", lambda o: (self._hold(o, self._brush_at(o, "lift_off", carry)), None, 1.0),
                  tol=0.012, timeout=15, max_step=0.012, noisy=False),
            Phase("back_off", lambda o: (self._hold(o, self._back_off(o, carry)), None, 1.0),
                  tol=0.012, timeout=20, max_step=move_step, group="place"),
            Phase("put_down", lambda o: (self._hold(o, self._back_off(o, 0.002)), None, 1.0),
                  tol=0.006, timeout=10, max_step=0.008, group="place"),
            Phase("release", lambda o: (self._wrist(o), None, 0.0), tol=1.0, hold=4, timeout=6, noisy=False),
            Phase("retreat", lambda o: (self._wrist_at(o, "retreat", 0.2), None, 0.0), tol=0.02, timeout=1000,
                  max_step=0.03, noisy=False),
        ]
        super().__init__(phases, noise=noise, seed=seed)

    def reset(self, seed: int | None = None) -> None:
        self.memo.clear()
        super().reset(seed)

    # --- reading the observation -----------------------------------------------------------------
    @staticmethod
    def _wrist(obs: dict) -> np.ndarray:
        return np.asarray(obs[keys.WRIST][:3], dtype=np.float64)

    def _wrist_at(self, obs: dict, key: str, z: float) -> np.ndarray:
        """The wrist's xy when ``key`` was first asked for, at height ``z``."""
        if key not in self.memo:
            self.memo[key] = self._wrist(obs)
        return np.array([*self.memo[key][:2], z])

    @staticmethod
    def _brush(obs: dict) -> np.ndarray:
        return token_pose(obs, BRUSH)[0]

    def _hold(self, obs: dict, brush_target: np.ndarray) -> np.ndarray:
        """Wrist target [3] that puts the held brush's origin at ``brush_target`` [3]."""
        return brush_target + self._wrist(obs) - self._brush(obs)

    def _brush_memo(self, obs: dict, key: str) -> np.ndarray:
        """The brush's position [3] when ``key`` was first asked for."""
        if key not in self.memo:
            self.memo[key] = self._brush(obs)
        return self.memo[key].copy()

    def _brush_at(self, obs: dict, key: str, z: float) -> np.ndarray:
        """The brush's xy when ``key`` was first asked for, at height ``z``."""
        if key not in self.memo:
            self.memo[key] = self._brush(obs)
        return np.array([*self.memo[key][:2], z])

    def _handle(self, obs: dict) -> np.ndarray:
        p = token_pose(obs, BRUSH)[0]
        rot6 = np.asarray(obs[keys.TOKENS][BRUSH][3:9], dtype=np.float64)
        z_axis = np.cross(rot6[:3], rot6[3:])
        return p + z_axis * self.cfg.grasp_height

    def _grasp_yaw(self, obs: dict) -> float:
        # fingers open along the brush's y axis (the push direction): yaw = brush yaw (mod π)
        return grasp_yaw(token_pose(obs, BRUSH)[1], symmetry=np.pi)

    def _pan(self, obs: dict) -> tuple[np.ndarray, float]:
        return token_pose(obs, PAN)

    def _sweep_yaw(self, obs: dict) -> float:
        """Wrist yaw that turns the held brush's head parallel to the dustpan entry (feedback on the
        measured brush and wrist yaws)."""
        wrist = np.asarray(obs[keys.WRIST], dtype=np.float64)
        wrist_yaw = float(np.arctan2(wrist[4], wrist[3]))
        return wrist_yaw + _wrap_pi(self._pan(obs)[1] - token_pose(obs, BRUSH)[1])

    def objects_uv(self, obs: dict) -> np.ndarray:
        """Dustpan-frame (u, v) ``[n, 2]`` of the objects in this episode."""
        pan, yaw = self._pan(obs)
        tok = np.asarray(obs[keys.TOKENS][FIRST_OBJECT:FIRST_OBJECT + MAX_OBJECTS, :3], dtype=np.float64)
        tok = tok[np.asarray(obs[keys.TOKEN_MASK][FIRST_OBJECT:FIRST_OBJECT + MAX_OBJECTS], dtype=bool)]
        return to_pan(tok[:, :2], pan, yaw)

    def outside(self, obs: dict, margin: float = 0.004) -> np.ndarray:
        """(u, v) of the objects not yet ``margin`` (m) inside the dustpan's floor ``[m, 2]``."""
        c = self.cfg
        uv = self.objects_uv(obs)
        inside = ((uv[:, 1] > c.entry_v + c.object_half + margin)
                  & (np.abs(uv[:, 0]) < c.pan_inner_half[0] - 0.3 * c.object_half - margin))
        return uv[~inside]

    # --- waypoints -------------------------------------------------------------------------------
    def plan(self, obs: dict, k: int) -> dict | None:
        """Stroke ``k``, planned once when it is first asked for: None if every object is in already,
        else its start (behind the rearmost object still outside) and end (the head ``penetration``
        past the entry edge), world xy of the brush origin, on a line along the dustpan axis through
        the middle of the outside objects (clipped so the head fits between the side walls)."""
        if k not in self.memo:
            c = self.cfg
            out = self.outside(obs)
            if len(out) == 0:
                self.memo[k] = None
            else:
                half_room = c.pan_inner_half[0] - c.head_half[0] - 0.005
                u = float(np.clip((out[:, 0].min() + out[:, 0].max()) / 2, -half_room, half_room))
                v0 = float(out[:, 1].min()) - c.object_half - c.head_half[1] - self.standoff
                v1 = c.entry_v + self.penetration - c.head_half[1]
                pan, yaw = self._pan(obs)
                self.memo[k] = {"start": from_pan([u, v0], pan, yaw), "end": from_pan([u, v1], pan, yaw)}
        return self.memo[k]

    def _planned(self, k: int, fn, stop: bool = False):
        """Waypoint of a phase of stroke ``k``: the brush target ``fn(obs) -> [3]`` turned into a wrist
        target, at the sweep yaw, hand closed. ``_target`` ends the phase at once instead when the
        stroke is skipped (``plan`` is None) or, with ``stop``, once every object is in."""

        def waypoint(obs):
            return self._hold(obs, fn(obs)), self._sweep_yaw(obs), 1.0

        waypoint.stroke, waypoint.stop = k, stop
        return waypoint

    def _stroke_point(self, k: int, which: str, z: float) -> np.ndarray:
        """``plan``'s ``which`` ("start" / "end") point of stroke ``k`` at brush height ``z``."""
        return np.array([*self.memo[k][which], z])

    def _target(self, obs: dict, i: int):
        """The waypoint plus noise, or the measured wrist for a stroke phase with nothing to sweep.
        While the brush is carried or stroking its head stays at least ``min_clearance`` above the
        table (an operator lifts a scraping brush: noise only raises it)."""
        fn = self.phases[i].waypoint
        k = getattr(fn, "stroke", None)
        if k is not None and (self.plan(obs, k) is None or (fn.stop and len(self.outside(obs)) == 0)):
            # nothing (left) to sweep: hold still, noise-free, so the phase ends at once
            return self._wrist(obs), self._cmd_yaw if self._cmd_rot is None else self._cmd_rot, 1.0
        pos, orient, closure = super()._target(obs, i)
        if self.phases[i].name.startswith(("lift", "raise", "behind", "lower", "stroke", "back_off")):
            floor = self._wrist(obs)[2] - self._brush(obs)[2] + self.min_clearance
            pos = np.array([pos[0], pos[1], max(pos[2], floor)])
        return pos, orient, closure

    def _back_off(self, obs: dict, z: float) -> np.ndarray:
        """Where the brush is put down: on its last stroke line, ``set_down_gap`` in front of the
        ramp's foot (clear of the dustpan), at height ``z``."""
        if "back_off" not in self.memo:
            c = self.cfg
            pan, yaw = self._pan(obs)
            u = float(to_pan(self._brush(obs)[:2], pan, yaw)[0])
            v = c.entry_v - c.ramp_length - c.head_half[1] - self.set_down_gap
            self.memo["back_off"] = from_pan([u, v], pan, yaw)
        return np.array([*self.memo["back_off"], z])
