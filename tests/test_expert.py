"""Scripted Box expert: solves the task on both embodiments at zero noise; noise makes it worse."""

import pytest

from dgacrl.eval.rollout import evaluate
from dgacrl.experts import make_expert


@pytest.mark.parametrize("fixture", ["franka_env", "hand_env"])
def test_expert_solves_box_at_zero_noise(fixture, request):
    env = request.getfixturevalue(fixture)
    expert = make_expert(env, noise=0.0, seed=0)
    stats = evaluate(env, expert.act, episodes=6, seed=100, reset=expert.reset)
    assert stats.successes >= 5, stats.as_dict()
    assert stats.invalid == 0
    assert max(stats.steps) < env.task.max_steps


def test_expert_degrades_with_noise(hand_env):
    clean = make_expert(hand_env, noise=0.0, seed=0)
    noisy = make_expert(hand_env, noise=2.0, seed=0)
    s0 = evaluate(hand_env, clean.act, episodes=6, seed=200, reset=clean.reset)
    s2 = evaluate(hand_env, noisy.act, episodes=6, seed=200, reset=noisy.reset)
    assert s2.successes < s0.successes


def test_subgoals_advance_in_order(franka_env):
    env = franka_env
    expert = make_expert(env, noise=0.0, seed=0)
    obs, info = env.reset(seed=5)
    expert.reset()
    seen = [int(info["subgoal"])]
    done = False
    while not done:
        obs, r, term, trunc, info = env.step(expert.act(obs))
        if int(info["subgoal"]) != seen[-1]:
            seen.append(int(info["subgoal"]))
        done = term or trunc
    assert info["success"] and r == 1.0
    assert seen == [0, 1, 2, 3]


def test_negative_noise_rejected(hand_env):
    with pytest.raises(ValueError, match="noise must be >= 0"):
        make_expert(hand_env, noise=-1)
