"""The floating "human hand": the embodiment that records the human-video corpus.

A mocap target is welded to a free-floating palm (so the palm is a dynamic body that pushes objects and
feels contacts) with a broad thumb and a slim two-segment index finger that slide towards each other,
coupled by an equality constraint and driven by one position actuator. Its geometry is deliberately
unlike a parallel-jaw gripper: a wide flat palm, fingers of different length and thickness.

The wrist command is tracked by the mocap body (no IK); closure c in [0, 1] drives the fingers. Within a
control step the mocap target moves from the previous command to the new one at constant speed (a
first-order hold over the physics substeps, ``Hand.advance``), as a real hand moves between two video
frames; a target that jumped once per control step would hit objects with an impulse.
"""

from __future__ import annotations

import mujoco
import numpy as np

from dgacrl.envs.embodiments.base import Embodiment, Workspace, top_down_rotation

PREFIX = "hand/"
FINGER_TRAVEL = 0.045  # m each finger moves from open (c = 0) to closed (c = 1)
FINGER_Y = 0.058  # open finger axis offset from the grasp axis
THUMB_RADIUS = 0.014
INDEX_PAD_RADIUS = 0.0105  # the index's fingertip pad (its proximal segment is slimmer)
#: both finger axes sit this much towards the thumb (−y) so that the grasp point lies midway between the
#: pad *surfaces* of the thick thumb and the slim index (base.py's convention), not between their axes
FINGER_SHIFT = (THUMB_RADIUS - INDEX_PAD_RADIUS) / 2
PALM_OFFSET = 0.075  # palm centre sits this far behind the grasp point along -z (grasp frame)
HOME_POS = np.array([0.45, 0.0, 0.35])
SKIN = [0.87, 0.68, 0.56, 1.0]


class Hand(Embodiment):
    """Mocap-driven two-finger hand; the first hand slot of the action drives it."""

    name = "hand"
    workspace = Workspace(low=(0.05, -0.55, 0.012), high=(0.95, 0.55, 0.6))
    grasp_site = PREFIX + "grasp"

    def build(self, spec: mujoco.MjSpec) -> None:
        world = spec.worldbody
        home_quat = _quat(top_down_rotation())
        mocap = world.add_body(name=PREFIX + "mocap", mocap=True, pos=list(HOME_POS), quat=list(home_quat))
        mocap.add_site(name=PREFIX + "target", size=[0.005] * 3, rgba=[0, 1, 0, 0], group=4)

        palm = world.add_body(name=PREFIX + "palm", pos=list(HOME_POS), quat=list(home_quat), gravcomp=1.0)
        palm.add_freejoint(name=PREFIX + "root")
        palm.add_site(name=self.grasp_site, size=[0.006] * 3, rgba=[1, 0, 0, 0], group=4)
        geom = dict(rgba=SKIN, friction=[1.5, 0.02, 0.0005], condim=6, solref=[0.01, 1.0])
        palm.add_geom(name=PREFIX + "palm", type=mujoco.mjtGeom.mjGEOM_BOX, size=[0.04, 0.05, 0.014],
                      pos=[0, 0, -PALM_OFFSET], mass=0.35, **geom)
        palm.add_geom(name=PREFIX + "knuckles", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.016, 0.04, 0],
                      pos=[0, 0, -PALM_OFFSET + 0.014], quat=[0.7071068, 0.7071068, 0, 0], mass=0.05, **geom)
        # Thumb: short and thick, on -y. Index: long and slim with a fingertip pad, on +y.
        thumb = palm.add_body(name=PREFIX + "thumb", pos=[0, -FINGER_Y - FINGER_SHIFT, 0], gravcomp=1.0)
        thumb.add_joint(name=PREFIX + "thumb", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 1, 0],
                        range=[0, FINGER_TRAVEL], damping=2.0, armature=0.01)
        thumb.add_geom(name=PREFIX + "thumb", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[THUMB_RADIUS, 0, 0],
                       fromto=[0, 0, -PALM_OFFSET + 0.01, 0, 0.004, 0.0], mass=0.04, **geom)
        index = palm.add_body(name=PREFIX + "index", pos=[0, FINGER_Y - FINGER_SHIFT, 0], gravcomp=1.0)
        index.add_joint(name=PREFIX + "index", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, -1, 0],
                        range=[0, FINGER_TRAVEL], damping=2.0, armature=0.01)
        index.add_geom(name=PREFIX + "index_proximal", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.009, 0, 0],
                       fromto=[0, 0, -PALM_OFFSET + 0.01, 0, 0, -0.01], mass=0.02, **geom)
        index.add_geom(name=PREFIX + "index_distal", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[INDEX_PAD_RADIUS, 0, 0],
                       fromto=[0, 0, -0.01, 0, -0.004, 0.004], mass=0.01, **geom)

        spec.add_equality(type=mujoco.mjtEq.mjEQ_WELD, name1=PREFIX + "mocap", name2=PREFIX + "palm",
                          objtype=mujoco.mjtObj.mjOBJ_BODY, solref=[0.01, 1.0],
                          solimp=[0.95, 0.99, 0.001, 0.5, 2.0])
        spec.add_equality(type=mujoco.mjtEq.mjEQ_JOINT, name1=PREFIX + "index", name2=PREFIX + "thumb",
                          objtype=mujoco.mjtObj.mjOBJ_JOINT)
        spec.add_actuator(name=PREFIX + "fingers", target=PREFIX + "thumb",
                          trntype=mujoco.mjtTrn.mjTRN_JOINT, gainprm=[300] + [0] * 9,
                          biasprm=[0, -300, -10] + [0] * 7,
                          biastype=mujoco.mjtBias.mjBIAS_AFFINE, gaintype=mujoco.mjtGain.mjGAIN_FIXED,
                          ctrlrange=[0, FINGER_TRAVEL], ctrllimited=True, forcerange=[-30, 30],
                          forcelimited=True)

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self._site_id = model.site(self.grasp_site).id
        self._mocap_id = int(model.body_mocapid[model.body(PREFIX + "mocap").id])
        root = model.joint(PREFIX + "root").id
        self._root_qadr = int(model.jnt_qposadr[root])
        self._root_dadr = int(model.jnt_dofadr[root])
        self._finger_qadr = np.array([model.jnt_qposadr[model.joint(PREFIX + j).id] for j in ("thumb", "index")])
        self._finger_act = model.actuator(PREFIX + "fingers").id
        bodies = {model.body(PREFIX + b).id for b in ("palm", "thumb", "index")}
        self._geom_ids = np.array([g for g in range(model.ngeom) if model.geom_bodyid[g] in bodies])
        self._home_pos = HOME_POS.copy()
        self._home_rot = top_down_rotation()
        #: the mocap target before the last ``command`` (where ``advance`` starts the step's motion)
        self._previous_target = (HOME_POS.copy(), _quat(self._home_rot))

    def reset(self, model, data, rng) -> None:
        quat = _quat(self._home_rot)
        data.mocap_pos[self._mocap_id] = self._home_pos
        data.mocap_quat[self._mocap_id] = quat
        self._previous_target = (self._home_pos.copy(), quat.copy())
        data.qpos[self._root_qadr:self._root_qadr + 3] = self._home_pos
        data.qpos[self._root_qadr + 3:self._root_qadr + 7] = quat
        data.qvel[self._root_dadr:self._root_dadr + 6] = 0.0
        data.qpos[self._finger_qadr] = 0.0
        data.ctrl[self._finger_act] = 0.0

    def command(self, model, data, pos, rot, closure) -> None:
        """Set the mocap target to the commanded grasp pose (``advance`` moves it there within the step;
        a plain ``mj_step`` after ``command`` jumps to it) and the finger servo to ``closure``."""
        i = self._mocap_id
        self._previous_target = (data.mocap_pos[i].copy(), data.mocap_quat[i].copy())
        data.mocap_pos[i] = pos
        data.mocap_quat[i] = _quat(rot)
        data.ctrl[self._finger_act] = FINGER_TRAVEL * float(np.clip(closure, 0.0, 1.0))

    def advance(self, model, data, n_substeps: int) -> None:
        """Physics of one control step with the mocap target interpolated from the previous command to
        this one: after physics step k of n it stands at k / n of the way (linear in position, slerp in
        orientation), so the palm is pulled along at constant speed instead of by a jump."""
        i = self._mocap_id
        pos1, quat1 = data.mocap_pos[i].copy(), data.mocap_quat[i].copy()
        pos0, quat0 = self._previous_target
        if np.array_equal(pos0, pos1) and np.array_equal(quat0, quat1):
            mujoco.mj_step(model, data, n_substeps)
            return
        alpha = np.arange(1, n_substeps + 1) / n_substeps
        targets = np.hstack([pos0 + alpha[:, None] * (pos1 - pos0), _slerp(quat0, quat1, alpha)])
        pos, quat, step = data.mocap_pos[i], data.mocap_quat[i], mujoco.mj_step  # views into MjData
        for target in targets:
            pos[:], quat[:] = target[:3], target[3:]
            step(model, data)

    def closure(self, model, data) -> float:
        return float(np.clip(np.mean(data.qpos[self._finger_qadr]) / FINGER_TRAVEL, 0.0, 1.0))

    @property
    def contact_geom_ids(self) -> np.ndarray:
        return self._geom_ids


def _quat(rot: np.ndarray) -> np.ndarray:
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot, dtype=float).reshape(-1))
    return quat


def _slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Unit quaternions ``[len(t), 4]`` along the shorter arc from ``q0 [4]`` (t = 0) to ``q1 [4]`` (t = 1)."""
    if np.dot(q0, q1) < 0.0:
        q1 = -q1
    theta = float(np.arccos(np.clip(np.dot(q0, q1), -1.0, 1.0)))
    if theta < 1e-6:
        q = q0 + t[:, None] * (q1 - q0)
    else:
        q = (np.sin((1.0 - t) * theta)[:, None] * q0 + np.sin(t * theta)[:, None] * q1) / np.sin(theta)
    return q / np.linalg.norm(q, axis=1, keepdims=True)
