"""The proposer's contact for "open the drawer" is the drawer's pull tab (``ContactGeometry.drawer_tab``,
derived from the drawer token alone), and a gripper brought there by pre-contact pinches the tab and pulls
the drawer open, on the Stretch and on the hand (docs/tasks.md, "Known gaps")."""

import numpy as np
import pytest

from dgacrl import keys
from dgacrl.envs import make_env
from dgacrl.envs.tasks.socks import DRAWER_TAB
from dgacrl.experts.waypoints import Phase, WaypointExpert
from dgacrl.improve.affordances import joint_frame
from dgacrl.improve.precontact import AdaptationController, PreContactConfig
from dgacrl.improve.proposer import AffordanceProposer

SEEDS = range(5)
#: pre-contact without its action variation (re-targets, near-misses), so it goes straight to the contact
STRAIGHT = PreContactConfig(retarget_prob=0.0, near_miss_prob=0.0)


def _open_candidate(env, obs):
    return next(c for c in AffordanceProposer().candidates(env, obs) if c.instruction == "open the drawer")


@pytest.mark.parametrize("embodiment", ["stretch", "hand"])
def test_open_drawer_contact_is_the_pull_tab(embodiment):
    """Within 1.5 cm of the tab geom's centre in the sim, fingers opening across the pull (the tab's
    thickness) with the open hand, as the ``open_drawer`` expert pinches it."""
    env = make_env("open_drawer", embodiment)
    base = env.unwrapped
    tab = base.model.geom(DRAWER_TAB).id
    for seed in SEEDS:
        obs, _ = env.reset(seed=seed)
        c = _open_candidate(env, obs)
        assert c.aff.kind == "pull" and c.contact.closure == 0.0
        assert np.linalg.norm(c.contact.position - base.data.geom_xpos[tab]) < 0.015
        _, axis, _ = joint_frame(env, c.obj.index)  # the opening direction (-x, towards the robot)
        fingers = np.array([-np.sin(c.contact.yaw), np.cos(c.contact.yaw)])  # they open along the yaw's local y
        assert abs(fingers @ axis[:2]) < 1e-6
    env.close()


@pytest.mark.parametrize("embodiment", ["stretch", "hand"])
def test_gripper_reaches_the_tab_contact_pinches_and_pulls_the_drawer_open(embodiment):
    """Pre-contact (from above) ends at the contact, not on top of the tab; closing there and pulling
    along the opening at 1.2 cm per step opens the drawer with both fingers on the tab while it moves."""
    env = make_env("open_drawer", embodiment)
    base = env.unwrapped
    m, d, tab = base.model, base.data, base.model.geom(DRAWER_TAB).id
    fingers = {m.geom_bodyid[g] for g in base.embodiment.contact_geom_ids}
    for seed in SEEDS:
        obs, _ = env.reset(seed=seed)
        c = _open_candidate(env, obs)
        ctl = AdaptationController(c.contact, cfg=STRAIGHT)
        descend = 0
        while not ctl.pre_contact_done:
            obs, *_ = env.step(ctl.act(obs))
            descend += ctl.phase == "descend"
        assert descend < STRAIGHT.descend_timeout  # reached, not timed out
        assert np.linalg.norm(obs[keys.WRIST][:3] - c.contact.position) < STRAIGHT.contact_tol + 1e-3
        _, axis, _ = joint_frame(env, c.obj.index)
        grip, goal = c.contact.position, c.contact.position + axis * base.task.cfg.drawer_travel
        pull = WaypointExpert([
            Phase("pinch", lambda o: (grip, c.contact.yaw, 1.0), tol=1.0, hold=5, timeout=8, noisy=False),
            Phase("pull", lambda o: (goal, c.contact.yaw, 1.0), tol=0.01, timeout=40, max_step=0.012, noisy=False)])
        pinched_while_moving, opened = [], False
        while not (pull.done or opened):
            before = base.task.opening(d)
            obs, *_ = env.step(pull.act(obs))
            opened = c.criterion.success(obs)
            if base.task.opening(d) > before + 0.005:
                bodies = {m.geom_bodyid[k.geom1 if k.geom2 == tab else k.geom2]
                          for k in d.contact[:d.ncon] if tab in (k.geom1, k.geom2)}
                pinched_while_moving.append(len(bodies & fingers) >= 2)
        assert opened and len(pinched_while_moving) >= 5 and all(pinched_while_moving)
    env.close()
