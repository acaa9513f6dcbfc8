"""DGAC's simulation-only scorers (improve/sim_scorer.py): the simulator scorer picks the candidate whose
executed outcome V scores highest, the rollout scorer gives every candidate of a state the same
continuation noise, replays are checked, and bad settings are refused with what to change."""

import json

import numpy as np
import pytest
import torch

from dgacrl import keys
from dgacrl.data.windows import EpisodeWindows, LiveHistory
from dgacrl.dgac import DGACConfig, DGACTransform
from dgacrl.improve.sim_scorer import (ReplayDivergence, SimulatorScorer, check_can_snapshot, check_scorer,
                                       state_seed)
from tests.test_improve import _improve, pretrained  # noqa: F401  (the module's tiny pretrained bundle)

MAX_STEPS = 24


@pytest.fixture(scope="module")
def failed(pretrained):  # noqa: F811
    """Two failed rollouts of the tiny policy on Box/Franka: ``(models, info, env, windows)``."""
    from dgacrl.eval.collect import RolloutEnv
    from dgacrl.improve.rollouts import make_policy, record
    from dgacrl.train.bundle import load_bundle

    models, info = load_bundle(pretrained)
    renv = RolloutEnv("box", "franka", {"history": info["window"].history, "n_points": info["config"].shapes.n_points},
                      {"max_steps": MAX_STEPS})
    env = renv.gym()
    instruction = env.unwrapped.instruction
    episodes, stats = record(renv, make_policy(models["policy"], info, instruction), [11, 12], "rollout_iter1",
                             workers=1)
    assert len(episodes) == 2 and stats.successes == 0
    from dataclasses import replace

    windows = EpisodeWindows(episodes, replace(info["window"], indicator=1), info["vocab"])
    yield models, info, env, windows
    env.close()


def _transform(models, windows, scorer=None, n=4):
    t = DGACTransform(models["policy"], models["dynamics"], models["value"],
                      DGACConfig(n_candidates=n, delta_v=2.0, delta_s=0.0, similarity="relative", seed=3),
                      scorer=scorer)
    return t.set_reference(windows.__getitems__(torch.arange(len(windows))))


def _states(windows, pairs):
    return windows.__getitems__(torch.tensor([int(windows.ep_start[e]) + t for e, t in pairs]))


def _execute_from_reset(env, windows, value, instruction_id, ep, t, chunk):
    """Independently of the scorer: reset to the episode's seed, replay its actions to t, play ``chunk``, V."""
    obs, _ = env.reset(seed=windows.metas[ep]["seed"])
    hist = LiveHistory(windows.cfg, instruction_id, indicator=1)
    actions = windows.frames[keys.ACTION][int(windows.ep_start[ep]):]
    for k in range(t):
        hist.push(obs)
        obs, *_ = env.step(actions[k].numpy())
    for a in chunk:
        hist.push(obs)
        obs, _, term, trunc, _ = env.step(a)
        if term or trunc:
            break
    hist.push(obs)
    with torch.no_grad():
        return float(value.eval()(hist.context()))


def test_simulator_scorer_picks_the_best_executed_candidate(failed):
    models, info, env, windows = failed
    iid = int(windows.ep_instruction[0])
    pairs = [(0, 0), (0, 5), (0, 10), (1, 5)]  # in order: each episode is replayed once
    scorer = SimulatorScorer("simulator", env, windows, models["value"], iid)
    out = _transform(models, windows, scorer)(_states(windows, pairs))
    assert out[keys.REPAIRED].all()  # thresholds disabled: every state is scored and repaired
    # the same candidates (same seed, same noise) from the learned transform, executed independently
    learned = _transform(models, windows)
    chunks, _, _ = learned.candidates(_states(windows, pairs), out[keys.RETRIEVED_INDEX])
    for i, (ep, t) in enumerate(pairs):
        v = [_execute_from_reset(env, windows, models["value"], iid, ep, t, c) for c in chunks[i].numpy()]
        best = int(np.argmax(v))
        assert torch.equal(out[keys.ACTION_CHUNK][i], chunks[i, best]), (i, v)
        assert float(out[keys.PRED_VALUE][i]) == pytest.approx(max(v), abs=1e-5)
    st = scorer.stats()
    assert st["scorer"] == "simulator" and st["scored_states"] == 4 and st["scored_candidates"] == 16
    assert st["replayed_episodes"] == 2 and st["scorer_seconds"] > 0


def test_rollout_scorer_shares_the_continuation_noise_of_a_state(failed):
    from dgacrl.improve.rollouts import make_actor

    models, info, env, windows = failed
    iid = int(windows.ep_instruction[0])
    actor = make_actor(models["policy"], info, env.unwrapped.instruction)
    scorer = SimulatorScorer("rollout", env, windows, models["value"], iid, actor=actor, seed=7)
    td = _states(windows, [(0, 5), (1, 10)])
    chunks = td[keys.ACTION_CHUNK][:, None].repeat(1, 3, 1, 1)  # three copies of the played chunk ...
    chunks[:, 2] += 0.05  # ... and a different one
    s1 = scorer(td, chunks)
    s2 = scorer(td, chunks)
    assert torch.equal(s1, s2)  # deterministic: the noise comes from state_seed(seed, episode, step)
    assert torch.equal(s1[:, 0], s1[:, 1])  # identical candidates of one state score the same
    assert ((s1 < 0) & (s1 >= -1)).all()  # the tiny policy fails: -gamma^k
    assert state_seed(7, 0, 5) != state_seed(7, 0, 10) and state_seed(7, 0, 5) == state_seed(7, 0, 5)
    st = scorer.stats()
    assert st["scorer"] == "rollout" and st["scored_states"] == 4 and st["candidate_success"] == 0.0


def test_subsample_leaves_other_states_unscored(failed):
    models, info, env, windows = failed
    scorer = SimulatorScorer("simulator", env, windows, models["value"], int(windows.ep_instruction[0]),
                             states={(0, 5)})
    out = _transform(models, windows, scorer)(_states(windows, [(0, 0), (0, 5)]))
    assert out[keys.REPAIRED].tolist() == [False, True] and out[keys.RECOVERABLE].all()
    assert torch.isnan(out[keys.PRED_VALUE][0]) and scorer.stats()["skipped_states"] == 1
    assert torch.equal(out[keys.ACTION_CHUNK][0], out[keys.ORIGINAL_ACTION][0])


def test_replay_divergence_is_an_error(failed):
    models, info, env, windows = failed
    import copy

    bad = copy.copy(windows)
    bad.frames = windows.frames.clone()
    bad.frames[keys.ACTION][int(windows.ep_start[1]) + 2] += 0.05  # a recorded action that was not played
    scorer = SimulatorScorer("simulator", env, bad, models["value"], int(windows.ep_instruction[0]))
    td = _states(windows, [(1, 6)])
    with pytest.raises(ReplayDivergence, match="diverged at step 3"):
        scorer(td, td[keys.ACTION_CHUNK][:, None])


def test_bad_scorer_settings(failed, tmp_path):
    import gymnasium as gym

    from dgacrl.cli import main

    with pytest.raises(ValueError, match="Unknown dgac.scorer='oracle'; choose one of \\['learned', 'simulator'"):
        check_scorer("oracle")
    with pytest.raises(SystemExit, match="Unknown dgac.scorer='oracle'"):
        main(["improve", "dgac.scorer=oracle", f"out={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    with pytest.raises(SystemExit, match="dgac.rollout_states must be >= 1"):
        main(["improve", "dgac.scorer=rollout", "dgac.rollout_states=0", f"out={tmp_path}",
              f"hydra.run.dir={tmp_path}/h"])
    cart = gym.make("CartPole-v1")
    with pytest.raises(ValueError, match="dgac.scorer=rollout restores failed states .* CartPoleEnv has no snapshot"):
        check_can_snapshot(cart, "rollout")
    with pytest.raises(ValueError, match="method=dagger restores failed states .*; choose another method"):
        check_can_snapshot(cart, who="method=dagger", instead="choose another method")
    models, info, env, windows = failed
    with pytest.raises(ValueError, match="has no snapshot"):
        SimulatorScorer("simulator", cart, windows, models["value"], 0)
    with pytest.raises(ValueError, match="needs the policy's actor"):
        SimulatorScorer("rollout", env, windows, models["value"], 0)


def test_improve_with_the_simulator_scorer(pretrained, tmp_path):  # noqa: F811
    """The loop with dgac.scorer=simulator: stats in results.json; resuming with another scorer is refused."""
    out = tmp_path / "sim"
    res = _improve(pretrained, out, "dgac", "dgac.delta_v=2.0", "dgac.delta_s=0.0", "dgac.scorer=simulator",
                   "dgac.n_candidates=2")
    d = res["dgac"]
    it = d["per_iteration"][0]
    assert d["scorer"] == "simulator" and d["scored_states"] == d["repaired"]
    assert d["recoverable"] == d["scored_states"] + it["terminal_states"]  # a last frame is not executed
    assert it["scorer"] == "simulator" and it["scored_candidates"] == 2 * it["scored_states"]
    assert it["replayed_episodes"] >= (1 if it["scored_states"] else 0)
    assert json.loads((out / "stages.json").read_text())["config"]["dgac_scorer"] == "dgac.scorer=simulator"
    assert "Scorer: simulator (analysis of simulation, not the method)" in (out / "report.md").read_text()
    with pytest.raises(SystemExit, match="It was run with dgac.scorer=simulator, not dgac.scorer=learned: pass"):
        _improve(pretrained, out, "dgac", "dgac.delta_v=2.0", "dgac.delta_s=0.0", "dgac.n_candidates=2")
    # the rollout scorer on a subsample of one state per iteration
    res = _improve(pretrained, tmp_path / "roll", "dgac", "dgac.delta_v=2.0", "dgac.delta_s=0.0",
                   "dgac.scorer=rollout", "dgac.rollout_states=1", "dgac.n_candidates=2")
    it = res["dgac"]["per_iteration"][0]
    assert it["scorer"] == "rollout" and it["scored_states"] == min(1, it["recoverable"] - it["terminal_states"])
    assert it["repaired"] == it["scored_states"] and it["rollout_states"] == 1
    assert it["eligible_states"] == it["recoverable"] - it["terminal_states"]
