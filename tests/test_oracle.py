"""The expert oracle (improve/oracle.py): the scripted expert's chunk at restored failed states."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dgacrl import keys
from dgacrl.improve.oracle import expert_corrections, resume_expert
from tests.test_improve import pretrained  # noqa: F401  (the module's tiny pretrained bundle)
from tests.test_scorers import MAX_STEPS, failed  # noqa: F401


def _expert_chunk_from_reset(env, windows, ep, t, horizon):
    """Independently of the oracle: reset to the episode's seed, replay its actions to t, resume the expert."""
    obs, _ = env.reset(seed=windows.metas[ep]["seed"])
    actions = windows.frames[keys.ACTION][int(windows.ep_start[ep]):]
    for k in range(t):
        obs, *_ = env.step(actions[k].numpy())
    base = env.unwrapped
    expert = resume_expert(env, base.task.evaluate(base.model, base.data, base.embodiment).subgoal)
    out = []
    for _ in range(horizon):
        a = expert.act(obs)
        out.append(a)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    return np.stack(out)


def test_expert_chunks_at_restored_states(failed):  # noqa: F811
    models, info, env, windows = failed
    H = windows.cfg.chunk
    last = int(windows.ep_len[0]) - 1
    pairs = [(1, 3), (0, 0), (0, 5), (0, last), (0, last - 2)]  # out of order; a terminal frame; an end inside
    index = torch.tensor([int(windows.ep_start[e]) + t for e, t in pairs])
    relabels, stats = expert_corrections(env, windows, index)
    assert windows.frame_step[index].tolist() == [t for _, t in pairs]
    assert relabels["action_chunk"].shape == (len(pairs), H, 20)
    assert relabels["repaired"].tolist() == [True, True, True, False, True]  # the terminal frame has no chunk
    assert stats.corrected == 4 and stats.states == 5
    assert stats.recovered == 0  # the test episodes' budget (24 steps) is too short for a whole Box episode
    for r, (ep, t) in enumerate(pairs):
        if t == last:
            continue
        want = _expert_chunk_from_reset(env, windows, ep, t, H)
        got = relabels["action_chunk"][r].numpy()
        np.testing.assert_allclose(got[:len(want)], want, atol=1e-6)
        assert np.allclose(got[len(want):], want[-1])  # padded with the last command where the episode ended
    # the expert moves towards the object from the first frame: its chunk is not the failing policy's
    own = windows.__getitems__(index[:1])[keys.ACTION_CHUNK][0]
    assert not torch.allclose(relabels["action_chunk"][0], own)


def test_expert_oracle_refuses_a_task_without_resume_phases():
    from dgacrl.envs import make_env

    env = make_env("push", "franka")
    try:
        with pytest.raises(ValueError, match="RESUME_PHASE"):
            resume_expert(env, 0)
    finally:
        env.close()


def test_recovered_states_with_the_full_budget(pretrained):  # noqa: F811
    """From early frames of a failed Box episode with the task's full budget the resumed expert succeeds."""
    from dataclasses import replace

    from dgacrl.data.windows import EpisodeWindows
    from dgacrl.eval.collect import RolloutEnv
    from dgacrl.improve.rollouts import make_policy, record
    from dgacrl.train.bundle import load_bundle

    models, info = load_bundle(pretrained)
    renv = RolloutEnv("box", "franka", {"history": info["window"].history, "n_points": info["config"].shapes.n_points})
    env = renv.gym()
    try:
        episodes, st = record(renv, make_policy(models["policy"], info, env.unwrapped.instruction), [13],
                              "rollout_iter1", workers=1)
        assert st.successes == 0 and int(episodes[0][0].batch_size[0]) > MAX_STEPS
        windows = EpisodeWindows(episodes, replace(info["window"], indicator=1), info["vocab"])
        relabels, stats = expert_corrections(env, windows, torch.tensor([0, 2]))
        assert relabels["recovered"].tolist() == [True, True] and stats.recovered == 2
        assert stats.recovered_by_subgoal == {0: [2, 2]}
    finally:
        env.close()


def test_state_resume_descends_from_above_the_object(failed):  # noqa: F811
    from dgacrl.experts.waypoints import token_pose

    env = failed[2]
    obs, _ = env.reset(seed=3)
    obj, _ = token_pose(obs, 0)
    names = lambda e: e.phases[e.phase].name  # noqa: E731
    near = dict(obs)
    near[keys.WRIST] = obs[keys.WRIST].copy()
    near[keys.WRIST][:3] = obj + np.array([0.03, 0.0, 0.05])  # 3 cm beside, 5 cm above: a missed grasp
    assert names(resume_expert(env, 0, near, "state")) == "descend"
    assert names(resume_expert(env, 0, near, "subgoal")) == "approach"
    assert names(resume_expert(env, 0, obs, "state")) == "approach"  # the home pose, far above
    assert names(resume_expert(env, 1, near, "state")) == "transport"
    with pytest.raises(ValueError, match="resume"):
        resume_expert(env, 0, obs, "phase")
    from dgacrl.experts import make_expert

    with pytest.raises(ValueError, match="no phase 'fly'"):
        make_expert(env).start_at("fly")


def test_planned_correction_closes_on_the_command_that_reaches_the_contact():
    """``PlannedCorrection.act``: the planned motion's commands, then, from the step the pre-contact motion ends, the
    command of that step (not the one before) with the hand closed for a grasp contact, held after."""
    from types import SimpleNamespace

    import numpy as np

    from dgacrl.improve.oracle import PlannedCorrection

    class Motion:  # three planned commands; done after the third
        expert = True
        def __init__(self):
            self.steps = 0
        @property
        def pre_contact_done(self):
            return self.steps >= 3
        def act(self, obs):
            self.steps += 1
            return np.full(20, float(self.steps), np.float32)

    pc = PlannedCorrection.__new__(PlannedCorrection)
    pc.contact, pc.controller, pc._last = SimpleNamespace(closure=0.0), Motion(), None
    obs = {keys.WRIST: np.zeros(20, np.float32)}
    got = [pc.act(obs) for _ in range(5)]
    assert got[0][0] == 1.0 and got[1][0] == 2.0 and got[1][9] == 2.0  # the motion, the hand as planned
    assert got[2][0] == 3.0 and got[2][9] == got[2][19] == 1.0  # its last command, closed
    assert all(np.array_equal(g, got[2]) for g in got[3:])  # held
    pc.contact, pc.controller, pc._last = SimpleNamespace(closure=1.0), Motion(), None  # not a grasp: no closing
    assert [float(pc.act(obs)[9]) for _ in range(4)] == [1.0, 2.0, 3.0, 3.0]
