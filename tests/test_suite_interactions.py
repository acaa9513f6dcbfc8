"""Atomic interactions of the suite scenes (``envs/tasks/suite_interactions.py``): registration, the
instruction strings the proposer builds, adjusted initial states, success read from written sim state,
and the scripted expert solving seed 0 on the hand."""

import mujoco
import numpy as np
import pytest

from dgacrl import keys
from dgacrl.config import RecordHumanConfig
from dgacrl.envs import make_env
from dgacrl.envs.registry import TASKS
from dgacrl.envs.tasks.kitchen import BUTTON_SLIDE, LID_HINGE
from dgacrl.envs.tasks.microwave import HINGE
from dgacrl.envs.tasks.socks import DRAWER_JOINT, DRAWER_TAB, SOCKS
from dgacrl.envs.tasks.suite_interactions import (
    AFFORDANCE_OF,
    SUITE_INTERACTIONS,
    OpenDrawerConfig,
)
from dgacrl.experts import EXPERTS, make_expert
from dgacrl.improve.affordances import scene_instruction
from dgacrl.improve.proposer import AffordanceProposer
from tests.helpers import expert_episode

NAMES = sorted(SUITE_INTERACTIONS)


def _status(env):
    """Success and subgoal of the current sim state (after ``mj_forward``)."""
    base = env.unwrapped
    mujoco.mj_forward(base.model, base.data)
    s = base.task.evaluate(base.model, base.data, base.embodiment)
    return s.success, s.subgoal


def _set_joint(env, joint: str, q: float) -> None:
    base = env.unwrapped
    j = base.model.joint(joint).id
    base.data.qpos[base.model.jnt_qposadr[j]] = q
    base.data.qvel[base.model.jnt_dofadr[j]] = 0.0


def test_registered_with_stretch_and_hand_and_in_the_all_mixture():
    for name in NAMES:
        assert TASKS[name][1] == ("stretch", "hand") and name in EXPERTS
    assert set(NAMES) <= set(RecordHumanConfig(out="x", mixture=["all"]).mixture_weights())


@pytest.mark.parametrize("name", NAMES)
def test_instruction_is_the_proposers_string_and_it_is_proposed(name):
    env = make_env(name, "hand")
    obs, _ = env.reset(seed=0)
    task = env.unwrapped.task
    assert task.instruction == scene_instruction(*AFFORDANCE_OF[name])
    # the proposer, restricted to this one instruction (a vocabulary) and this affordance, proposes it here
    interaction, category = AFFORDANCE_OF[name]
    proposer = AffordanceProposer(weights={interaction: 1.0}, vocabulary=[task.instruction])
    proposal = proposer.propose(env, obs, np.random.default_rng(0))
    assert (proposal.instruction, proposal.interaction, proposal.category) == (task.instruction, interaction, category)
    env.close()


@pytest.mark.parametrize("name", NAMES)
def test_expert_solves_seed_0_on_the_hand(name):
    env = make_env(name, "hand")
    out = expert_episode(env, make_expert(env), seed=0)
    assert out["info"][keys.SUCCESS] and len(out["actions"]) < env.unwrapped.task.max_steps
    assert out["subgoals"][-1] == len(env.unwrapped.task.subgoals)
    env.close()


@pytest.mark.parametrize("embodiment", ["stretch", "hand"])
def test_open_drawer_expert_pinches_the_pull_tab_and_pulls(embodiment):
    """The drawer comes out because the closed fingers hold its pull tab (both fingers on the tab geom
    while it moves), not by friction on the panel: the same motion on both embodiments."""
    env = make_env("open_drawer", embodiment)
    base = env.unwrapped
    m, d, tab = base.model, base.data, base.model.geom(DRAWER_TAB).id
    expert = make_expert(env, noise=0.0, seed=0)
    for seed in (0, 1):
        obs, _ = env.reset(seed=seed)
        expert.reset()
        pinched_while_moving, done = [], False
        while not done:
            before = base.task.opening(d)
            obs, _, term, trunc, info = env.step(expert.act(obs))
            done = term or trunc
            if base.task.opening(d) > before + 0.005:
                bodies = {m.geom_bodyid[c.geom1 if c.geom2 == tab else c.geom2]
                          for c in d.contact[:d.ncon] if tab in (c.geom1, c.geom2)}
                pinched_while_moving.append(len(bodies & {m.geom_bodyid[g] for g in base.embodiment.contact_geom_ids}) >= 2)
        assert info[keys.SUCCESS] and len(pinched_while_moving) >= 5 and all(pinched_while_moving)
    env.close()


def test_drawer_success_from_the_opening():
    env = make_env("open_drawer", "hand")
    obs, _ = env.reset(seed=1)
    cfg = env.unwrapped.task.cfg
    assert float(obs[keys.TOKENS][0][-1]) == pytest.approx(0.0)  # starts shut
    assert _status(env) == (False, 0)
    _set_joint(env, DRAWER_JOINT, 0.55 * cfg.drawer_travel)
    assert _status(env) == (False, 1)  # moved, not far enough
    _set_joint(env, DRAWER_JOINT, 0.61 * cfg.drawer_travel)
    assert _status(env)[0]
    env.close()
    env = make_env("close_drawer", "hand")
    obs, _ = env.reset(seed=1)
    assert float(obs[keys.TOKENS][0][-1]) >= 0.9  # starts open, as in Socks
    _set_joint(env, DRAWER_JOINT, 0.02)
    assert _status(env) == (False, 1)
    _set_joint(env, DRAWER_JOINT, 0.005)
    assert _status(env)[0]
    env.close()
    with pytest.raises(ValueError, match="start_opening"):
        OpenDrawerConfig(start_opening=0.1)


def test_a_sock_counts_only_when_held_up():
    env = make_env("pick_sock", "hand")
    env.reset(seed=0)
    base = env.unwrapped
    jid = base.model.body_jntadr[base.model.body(SOCKS[1]).id]
    base.data.qpos[base.model.jnt_qposadr[jid] + 2] += 0.1  # lifted 10 cm, but nobody holds it
    assert _status(env) == (False, 0)
    env.close()


def test_button_releases_the_lid_only_past_press_depth():
    env = make_env("press_button", "hand")
    env.reset(seed=0)
    base, cfg = env.unwrapped, env.unwrapped.task.cfg
    _set_joint(env, BUTTON_SLIDE, -0.5 * cfg.press_depth)
    _status(env)
    base.task.after_step(base.model, base.data, base.embodiment)
    assert _status(env) == (False, 0)
    _set_joint(env, BUTTON_SLIDE, -1.2 * cfg.press_depth)
    base.task.after_step(base.model, base.data, base.embodiment)
    assert _status(env)[0]
    env.close()


def test_lid_starts_open_stays_up_and_counts_closed_only_when_shut():
    env = make_env("close_lid", "hand")
    obs, _ = env.reset(seed=0)
    base, cfg = env.unwrapped, env.unwrapped.task.cfg
    assert base.task.lid_released and base.task.lid_angle(base.data) == pytest.approx(cfg.start_angle, abs=0.02)
    for _ in range(10):  # unattended, friction holds it up
        obs, *_ = env.step(_hold(obs))
    assert base.task.lid_angle(base.data) > cfg.open_angle
    _set_joint(env, LID_HINGE, 0.1)
    assert _status(env) == (False, 1)
    _set_joint(env, LID_HINGE, 0.5 * cfg.closed_angle)
    assert _status(env)[0]
    env.close()


def test_door_success_from_the_hinge_angle():
    env = make_env("open_door", "hand")
    env.reset(seed=0)
    cfg = env.unwrapped.task.cfg
    assert _status(env) == (False, 0)
    _set_joint(env, HINGE, cfg.open_angle - 0.1)
    assert _status(env) == (False, 1)
    _set_joint(env, HINGE, cfg.open_angle + 0.02)
    assert _status(env)[0]
    env.close()


def _hold(obs) -> np.ndarray:
    """An action that keeps the hand where it is, open."""
    from dgacrl.experts.waypoints import Phase, WaypointExpert

    wrist = np.asarray(obs[keys.WRIST][:3], dtype=np.float64)
    return WaypointExpert([Phase("stay", lambda o: (wrist, None, 0.0), timeout=1000)]).act(obs)
