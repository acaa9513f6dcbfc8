"""Socks (Stretch task): specs, seeded randomization of the paper's variants, the drawer's dynamics,
success only when both socks are in the closed drawer, and the scripted expert on the hand and Stretch."""

import mujoco
import numpy as np
import pytest
from torchrl.envs.utils import check_env_specs

from dgacrl import keys
from dgacrl.envs import make_env, make_torchrl_env
from dgacrl.envs.embodiments.stretch import Stretch
from dgacrl.envs.manip_env import ManipulationEnv
from dgacrl.envs.observation import TOKEN_DIM
from dgacrl.envs.tasks.base import TaskStatus, set_free_pose
from dgacrl.envs.tasks.socks import SOCKS, SocksConfig, SocksTask
from dgacrl.eval.rollout import evaluate
from dgacrl.experts import make_expert
from dgacrl.experts.socks import SocksExpert
from tests.helpers import expert_episode, pose_action

# the Stretch's guaranteed reach (docs/stretch.md), which every prop and waypoint must respect
REACH_LOW, REACH_HIGH = np.array([0.12, -0.3]), np.array([0.5, 0.3])


@pytest.fixture(scope="module")
def env():
    e = make_env("socks", "hand")
    yield e
    e.close()


def test_specs_pass_check_env_specs():
    env = make_torchrl_env("socks", "hand", seed=0)
    check_env_specs(env)
    td = env.rollout(3)
    assert td[keys.NEXT, keys.TOKENS].shape == (3, 9, TOKEN_DIM)
    assert td[keys.NEXT, keys.TOKEN_MASK][0].sum() == 5  # the effector, drawer, two socks, basket
    env.close()


def test_seeded_reset_is_reproducible(env):
    other = make_env("socks", "hand")
    a, _ = env.reset(seed=7)
    b, _ = other.reset(seed=7)
    np.testing.assert_array_equal(a[keys.TOKENS], b[keys.TOKENS])
    np.testing.assert_array_equal(a[keys.POINTS], b[keys.POINTS])
    c, _ = env.reset(seed=8)
    assert not np.allclose(a[keys.TOKENS][1, :3], c[keys.TOKENS][1, :3])
    other.close()


def test_randomization_covers_the_paper_variants(env):
    task, cfg = env.task, env.task.cfg
    sides, basket_socks = set(), set()
    for seed in range(30):
        obs, info = env.reset(seed=seed)
        assert not info[keys.SUCCESS] and info[keys.SUBGOAL] == 0
        sides.add(task.basket_side)
        basket_socks.add(task.sock_in_basket)
        z = obs[keys.TOKENS]
        assert z[0, -1] >= cfg.open_range[0] - 0.01  # the drawer starts open
        for i in (1, 2):  # both socks rest (on the table or in the basket) inside the reach
            assert np.all(z[i, :2] >= REACH_LOW) and np.all(z[i, :2] <= REACH_HIGH)
            assert z[i, 2] < cfg.sock_half[2] + cfg.basket_wall + 0.005
        if task.sock_in_basket is not None:  # that sock lies inside the basket's walls
            rel = z[1 + task.sock_in_basket, :2] - z[3, :2]
            assert np.all(np.abs(rel) < cfg.basket_inner_half)
        assert np.sign(z[3, 1]) == task.basket_side  # basket token on the sampled side
        assert not any(task.sock_in_drawer(env.data, i) for i in range(2))
    assert sides == {-1, 1}
    assert basket_socks == {None, 0, 1}


def test_drawer_stays_where_it_is_left(env):
    env.reset(seed=0)
    task = env.task
    env.data.qpos[task._drawer_qadr] = 0.07
    mujoco.mj_forward(env.model, env.data)
    for _ in range(10):  # the hand hovers far above: nothing touches the drawer
        env.step(pose_action([0.3, 0.0, 0.35]))
    assert abs(task.opening(env.data) - 0.07) < 1e-3
    obs, *_ = env.step(pose_action([0.3, 0.0, 0.35]))
    assert obs[keys.TOKENS][0, -1] == pytest.approx(0.07 / task.cfg.drawer_travel, abs=0.01)


def _place(env, in_drawer: tuple[bool, bool], opening: float):
    """Write the simulator state: socks in the tray (or on the table) and the drawer at ``opening``."""
    task, m, d = env.task, env.model, env.data
    d.qpos[task._drawer_qadr] = opening
    mujoco.mj_forward(m, d)
    tray = d.xpos[task._drawer_id]
    z = tray[2] + task.cfg.drawer_wall + task.cfg.sock_half[2] + 1e-3
    for i, inside in enumerate(in_drawer):
        pos = [tray[0], tray[1] + (-0.035 if i == 0 else 0.035), z] if inside else [0.18, -0.2 + 0.4 * i,
                                                                                     task.cfg.sock_half[2]]
        set_free_pose(m, d, SOCKS[i], pos, 0.0)
    mujoco.mj_forward(m, d)
    return task.evaluate(m, d, env.embodiment)


def test_success_needs_both_socks_in_the_closed_drawer(env):
    env.reset(seed=1)
    travel = env.task.cfg.drawer_travel
    assert _place(env, (True, True), travel) == TaskStatus(False, 4)  # both in, drawer open: close it
    assert _place(env, (True, True), 0.02) == TaskStatus(False, 4)  # nearly closed is not "fully closed"
    assert _place(env, (True, False), 0.0) == TaskStatus(False, 2)  # closed, but one sock still outside
    assert _place(env, (False, False), 0.0) == TaskStatus(False, 0)
    status = _place(env, (True, True), 0.0)
    assert status.success and status.subgoal == 5


def test_expert_solves_on_the_hand_with_subgoals_in_order(env):
    expert = make_expert(env, noise=0.0, seed=0)
    assert isinstance(expert, SocksExpert)
    ep = expert_episode(env, expert, seed=3)
    assert ep["info"][keys.SUCCESS] and ep["reward"] == 1.0
    assert ep["subgoals"] == [0, 1, 2, 3, 4, 5]
    targets = ep["actions"][:, :3]  # every wrist target lies in the Stretch's guaranteed reach
    assert np.all(targets[:, :2] >= REACH_LOW) and np.all(targets[:, :2] <= REACH_HIGH)
    assert np.all(targets[:, 2] <= 0.4)
    stats = evaluate(env, expert.act, episodes=2, seed=10, reset=expert.reset)
    assert stats.successes == 2 and stats.invalid == 0, stats.as_dict()


def test_expert_solves_on_stretch():
    env = ManipulationEnv(SocksTask(), Stretch())
    expert = SocksExpert(noise=0.0, seed=0, cfg=env.task.cfg)
    stats = evaluate(env, expert.act, episodes=2, seed=0, reset=expert.reset)
    assert stats.successes == 2 and stats.invalid == 0, stats.as_dict()
    assert max(stats.steps) < env.task.max_steps
    env.close()


def test_stretch_picks_a_sock_lying_by_the_baskets_wall():
    """Seed 22 puts a sock in the basket 1.2 cm from its centre towards the wall the open fingers face:
    with fully open fingers (tips 9 cm from the grasp axis) the Stretch landed a finger on the wall and
    never got the sock; pre-closed over the basket it does."""
    env = ManipulationEnv(SocksTask(), Stretch())
    expert = SocksExpert(noise=0.0, seed=0, cfg=env.task.cfg)
    env.reset(seed=22)
    task = env.task
    i = task.sock_in_basket
    assert i is not None
    offset = env.data.xpos[task._sock_ids[i]][:2] - task.basket_xy
    assert abs(offset[1]) > 0.01
    stats = evaluate(env, expert.act, episodes=1, seed=22, reset=expert.reset)
    assert stats.successes == 1, stats.as_dict()
    env.close()


def test_bad_configs_say_what_to_fix():
    with pytest.raises(ValueError, match="tray must hold two socks side by side"):
        SocksConfig(drawer_inner_half=(0.06, 0.03))
    with pytest.raises(ValueError, match=r"raise basket_y by at least"):
        SocksConfig(basket_y=0.15)
    with pytest.raises(ValueError, match="p_sock_in_basket must be a probability"):
        SocksConfig(p_sock_in_basket=1.5)
    with pytest.raises(ValueError, match=r"sock_x_range must be \(lo, hi\)"):
        SocksConfig(sock_x_range=(0.4, 0.2))


def test_infeasible_layout_fails_loudly():
    env = make_env("socks", "hand", task_kwargs={"sock_x_range": (0.30, 0.31), "sock_y_range": (-0.01, 0.01),
                                                 "p_sock_in_basket": 0.0})
    with pytest.raises(RuntimeError, match="SocksTask: no acceptable sock layout in 10000 samples"):
        env.reset(seed=0)
    env.close()
