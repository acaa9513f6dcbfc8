"""Stretch 3 embodiment: builds in the shared scene, stable under random actions, reaches the placement
contract's box top-down and horizontally, closure maps to the gripper, grasps and lifts a cube."""

import importlib.util
import itertools

import mujoco
import numpy as np
import pytest

from dgacrl.envs.embodiments.base import top_down_rotation
from dgacrl.envs.embodiments.stretch import (
    ARM_JOINTS,
    PREFIX,
    Stretch,
    _robot_xml,
    front_rotation,
    stretch_urdf_path,
)
from dgacrl.envs.manip_env import ManipulationEnv
from dgacrl.envs.scene import make_scene_spec
from dgacrl.envs.tasks.base import set_free_pose
from dgacrl.envs.tasks.box import CONTAINER, OBJECT, BoxConfig, BoxTask
from dgacrl.experts.box import BoxExpert
from dgacrl.experts.waypoints import grasp_yaw, token_pose
from dgacrl.geometry import pack_action_np, pack_hand_np

BOX_CFG = BoxConfig(x_range=(0.2, 0.45), y_range=(-0.2, 0.2))
# the placement contract's box (docs/stretch.md)
CONTRACT_LOW, CONTRACT_HIGH = np.array([0.12, -0.3, 0.01]), np.array([0.5, 0.3, 0.4])
GRIPPER_BODIES = ("link_wrist_yaw", "link_wrist_pitch", "link_wrist_roll", "link_gripper_finger_left",
                  "link_gripper_finger_right")


@pytest.fixture(scope="module")
def env():
    e = ManipulationEnv(BoxTask(BOX_CFG), Stretch())
    yield e
    e.close()


def action(pos, rot, closure=0.0) -> np.ndarray:
    return pack_action_np([pack_hand_np(np.asarray(pos, float), rot, closure)]).astype(np.float32)


def clear_table(env) -> None:
    """Move the cube and the box to the far corners of the table, out of the robot's way."""
    set_free_pose(env.model, env.data, OBJECT, [0.9, 0.5, 0.03], 0.0)
    set_free_pose(env.model, env.data, CONTAINER, [0.9, -0.45, 0.001], 0.0)
    mujoco.mj_forward(env.model, env.data)


def geom_max_x(model, data, g) -> float:
    """Largest world x of geom ``g`` (its mesh vertices, or its bounding sphere)."""
    if model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
        return float(data.geom_xpos[g][0] + model.geom_rbound[g])
    mid = model.geom_dataid[g]
    v = model.mesh_vert[model.mesh_vertadr[mid]:model.mesh_vertadr[mid] + model.mesh_vertnum[mid]]
    return float((data.geom_xpos[g] + v @ data.geom_xmat[g].reshape(3, 3).T)[:, 0].max())


def test_builds_with_home_pose_and_workspace(env):
    emb, m = env.embodiment, env.model
    assert stretch_urdf_path().endswith("stretch_description_SE3_eoa_wrist_dw3_tool_sg3.urdf")
    assert m.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert {m.actuator(i).name for i in range(m.nu)} >= {
        PREFIX + n for n in ("base_translation", "base_rotation", "lift", "arm", "wrist_yaw", "wrist_pitch",
                             "wrist_roll", "gripper")}
    # workspace covers the contract's workspace; home is a top-down grasp above (0.3, 0, 0.3)
    assert np.all(np.array(emb.workspace.low) <= [0.1, -0.35, 0.0])
    assert np.all(np.array(emb.workspace.high) >= [0.55, 0.35, 0.45])
    pos, rot = emb.home_pose
    np.testing.assert_allclose(pos, [0.3, 0.0, 0.3], atol=0.01)
    np.testing.assert_allclose(rot, top_down_rotation(0.0), atol=1e-3)
    env.reset(seed=0)
    p, _ = emb.wrist_pose(env.data)
    np.testing.assert_allclose(p, pos, atol=2e-3)
    assert emb.closure(m, env.data) == pytest.approx(0.0, abs=0.02)
    # the base stands on the floor beside the table's near edge
    base = env.data.xpos[m.body(PREFIX + "base_link").id]
    assert base[2] == pytest.approx(-0.75) and base[0] < -0.1


@pytest.mark.parametrize("draw", ["fixed", "random"])
def test_random_actions_are_stable(env, draw):
    """300 random wrist targets inside the workspace (random rotations and closures): no MuJoCo warning,
    no invalid step, finite state. One fixed seed and one drawn afresh (reported on failure)."""
    seed = 0 if draw == "fixed" else int(np.random.SeedSequence().entropy % 2**31)
    rng = np.random.default_rng(seed)
    lo, hi = np.array(env.embodiment.workspace.low), np.array(env.embodiment.workspace.high)
    env.reset(seed=seed)
    for t in range(300):
        if t % 3 == 0:  # hold each target a few steps, alternating jumps and holds
            q = rng.normal(size=4)
            rot = np.zeros(9)
            mujoco.mju_quat2Mat(rot, q / np.linalg.norm(q))
            a = action(rng.uniform(lo, hi), rot.reshape(3, 3), rng.uniform())
        _, _, term, trunc, info = env.step(a)
        assert not info["invalid"], f"seed {seed}: unstable at step {t}"
        if term or trunc:
            env.reset(seed=seed + t)
    assert np.all(env.data.warning.number == 0), f"seed {seed}: warnings {env.data.warning.number}"
    assert np.all(np.isfinite(env.data.qpos)) and np.all(np.isfinite(env.data.qvel))


CORNERS = [np.array(c) for c in itertools.product(*zip(CONTRACT_LOW, CONTRACT_HIGH))]
POINTS = CORNERS + [(CONTRACT_LOW + CONTRACT_HIGH) / 2]


@pytest.mark.parametrize("grasp", ["top_down", "front"])
def test_reaches_the_contract_box(env, grasp):
    """IK error < 1 cm after 4 control steps at every corner (and the centre) of the contract box, for
    top-down grasps (yaw −π/2, 0, π/2) and a horizontal grasp along +x; the measured grasp frame follows
    within 1 cm, and neither the base, the mast, the lift nor the arm touches the table or crosses x = −0.1
    (mast, lift carriage)."""
    m, d, emb = env.model, env.data, env.embodiment
    table = m.geom("table").id
    grip = {m.body(PREFIX + b).id for b in GRIPPER_BODIES}
    body_geoms = set(emb.contact_geom_ids.tolist())
    non_gripper = {g for g in body_geoms if m.geom_bodyid[g] not in grip}
    mast = [g for g in body_geoms if m.geom_type[g] == mujoco.mjtGeom.mjGEOM_MESH
            and m.mesh(m.geom_dataid[g]).name in (PREFIX + "link_mast_collision", PREFIX + "link_lift_collision")]
    assert len(mast) == 3  # the mast, its extension, the lift carriage
    rots = [top_down_rotation(y) for y in (-np.pi / 2, 0.0, np.pi / 2)] if grasp == "top_down" else [front_rotation()]
    for pos, rot in itertools.product(POINTS, rots):
        env.reset(seed=0)
        clear_table(env)
        for t in range(12):
            env.step(action(pos, rot))
            if t == 3:
                assert emb.last_ik_error < 0.01, (pos, rot, emb.last_ik_error)
            for i in range(d.ncon):
                c = d.contact[i]
                assert not (table in (c.geom1, c.geom2) and {c.geom1, c.geom2} & non_gripper), (pos, t)
            assert max(geom_max_x(m, d, g) for g in mast) < -0.1, (pos, t)
        p, r = emb.wrist_pose(d)
        assert emb.last_ik_error < 1e-3
        # a horizontal grasp lower than the gripper body's half-height (~5 cm) rests on the table
        if grasp == "top_down" or pos[2] >= 0.06:
            assert np.linalg.norm(p - pos) < 0.01, (pos, p)
            assert np.linalg.norm(r - rot) < 0.05, (pos, r)
        assert np.all(np.abs(np.diff(d.qpos[[m.jnt_qposadr[m.joint(PREFIX + j).id] for j in ARM_JOINTS]]))
                      < 2e-3)  # the coupled telescoping joints stay equal


def test_closure_maps_to_the_gripper(env):
    m, d, emb = env.model, env.data, env.embodiment
    env.reset(seed=0)
    clear_table(env)
    pos, rot = emb.home_pose
    fingers = [m.body(PREFIX + n).id for n in ("link_gripper_finger_left", "link_gripper_finger_right")]
    gaps = []
    for c in (0.0, 0.5, 1.0):
        for _ in range(5):
            env.step(action(pos, rot, c))
        assert emb.closure(m, d) == pytest.approx(c, abs=0.03)
        site, frame = emb.wrist_pose(d)
        # fingertip extremes along the grasp frame's y axis (the finger-opening direction)
        ys = []
        for b in fingers:
            tips = [g for g in range(m.ngeom) if m.geom_bodyid[g] == b]
            g = max(tips, key=lambda g: np.linalg.norm(m.geom_pos[g]))
            mid = m.geom_dataid[g]
            v = m.mesh_vert[m.mesh_vertadr[mid]:m.mesh_vertadr[mid] + m.mesh_vertnum[mid]]
            w = d.geom_xpos[g] + v @ d.geom_xmat[g].reshape(3, 3).T
            ys.append((w - site) @ frame[:, 1])
            # fingertips are ahead of the wrist along +z, around the grasp origin
            assert ((w - site) @ frame[:, 2]).max() > 0 > ((w - site) @ frame[:, 2]).min()
        inner = sorted([ys[0].max(), ys[1].min()] if ys[0].mean() < 0 else [ys[1].max(), ys[0].min()])
        assert abs(inner[0] + inner[1]) < 2e-3  # the grasp origin lies midway between the pads
        gaps.append(inner[1] - inner[0])
    assert gaps[0] > 0.1 and gaps[0] > gaps[1] > gaps[2] and gaps[2] < 2e-3


def test_grasps_and_lifts_a_cube(env):
    """Scripted top-down pick: above the cube → descend → close → lift 10 cm; held by friction."""
    m, d, emb, task = env.model, env.data, env.embodiment, env.task
    obs, _ = env.reset(seed=3)
    obj = m.body(OBJECT).id
    start, yaw = token_pose(obs, 0)
    rot = top_down_rotation(grasp_yaw(yaw))
    cmd = emb.wrist_pose(d)[0]

    def go(target, closure, steps, max_step=0.03):
        nonlocal cmd
        for _ in range(steps):
            delta = np.asarray(target, float) - cmd
            cmd = cmd + delta * min(1.0, max_step / max(np.linalg.norm(delta), 1e-9))
            env.step(action(cmd, rot, closure))

    go(start + [0, 0, 0.1], 0.0, 15)
    go(start, 0.0, 8, max_step=0.02)
    go(start, 1.0, 6)
    assert emb.closure(m, d) > 0.3  # stopped by the cube, not closed
    go(start + [0, 0, 0.1], 1.0, 10)
    assert d.xpos[obj][2] > start[2] + 0.09
    assert task.held(m, d, emb)
    for _ in range(5):  # and it stays held
        env.step(action(cmd, rot, 1.0))
    assert d.xpos[obj][2] > start[2] + 0.09 and task.held(m, d, emb)


def test_box_expert_succeeds(env):
    expert = BoxExpert(noise=0.0, seed=0, cfg=BOX_CFG)
    for ep in range(2):
        obs, _ = env.reset(seed=100 + ep)
        expert.reset()
        done = False
        while not done:
            obs, _, term, trunc, info = env.step(expert.act(obs))
            done = term or trunc
        assert info["success"] and not info["invalid"], ep


def test_missing_urdf_package_gives_a_clear_error(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a, **k: None if name == "stretch_urdf" else real(name, *a, **k))
    _robot_xml.cache_clear()
    try:
        with pytest.raises(ImportError, match="pip install hello-robot-stretch-urdf"):
            Stretch().build(make_scene_spec())
    finally:
        _robot_xml.cache_clear()
