"""Value-guided chunk selection while acting (improve/guided.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dgacrl.data.windows import LiveHistory
from dgacrl.eval.policy_actor import PolicyActor
from dgacrl.improve.guided import GuidedActor, LearnedChunkScorer, SimulatorChunkScorer, make_chunk_scorer
from tests.test_improve import pretrained  # noqa: F401  (the module's tiny pretrained bundle)
from tests.test_scorers import failed  # noqa: F401


def _actions(env, actor, seed: int, steps: int) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    actor.reset(seed)
    out = []
    for _ in range(steps):
        a = actor.act(obs)
        out.append(a)
        obs, *_ = env.step(a)
    return np.stack(out)


def test_one_candidate_is_the_plain_policy(failed):  # noqa: F811
    models, info, env, _ = failed
    iid = info["vocab"].id(env.unwrapped.instruction)
    plain = PolicyActor(models["policy"], info["window"], iid, indicator=1)
    guided = GuidedActor(models["policy"], info["window"], iid, scorer=None, n_candidates=1, indicator=1)
    np.testing.assert_array_equal(_actions(env, plain, 7, 12), _actions(env, guided, 7, 12))
    assert guided.stats.decisions == 12 // plain.execute + (12 % plain.execute > 0)


class _Record:
    """A scorer that prefers the candidate whose last commanded x is largest, and records its inputs."""

    def __init__(self):
        self.calls = []

    def __call__(self, td, chunks, history):
        self.calls.append(chunks.clone())
        return chunks[:, -1, 0]


def test_the_best_scored_candidate_is_executed(failed):  # noqa: F811
    models, info, env, _ = failed
    iid = info["vocab"].id(env.unwrapped.instruction)
    scorer = _Record()
    actor = GuidedActor(models["policy"], info["window"], iid, scorer=scorer, n_candidates=5, indicator=1)
    acts = _actions(env, actor, 3, actor.execute * 2)
    assert len(scorer.calls) == 2 and scorer.calls[0].shape == (5, info["window"].chunk, 20)
    for k, chunks in enumerate(scorer.calls):
        best = int(chunks[:, -1, 0].argmax())
        np.testing.assert_allclose(acts[k * actor.execute:(k + 1) * actor.execute],
                                   chunks[best, :actor.execute].numpy())
    assert len(actor.stats.margins) == 2 and all(m >= 0 for m in actor.stats.margins)
    assert not torch.allclose(scorer.calls[0][0], scorer.calls[0][1])  # the candidates differ (their noise)


def _first_state(failed, seed: int = 5):  # noqa: F811
    """``(models, info, env, iid, obs, history)`` at the first frame of the episode of ``seed``."""
    models, info, env, _ = failed
    iid = info["vocab"].id(env.unwrapped.instruction)
    obs, _ = env.reset(seed=seed)
    hist = LiveHistory(info["window"], iid, indicator=1)
    hist.push(obs)
    return models, info, env, iid, obs, hist


def test_simulator_scorer_restores_the_state_and_scores_what_it_reached(failed):  # noqa: F811
    models, info, env, iid, obs, hist = _first_state(failed)
    H = info["window"].chunk
    wrist = torch.as_tensor(obs["wrist_state"], dtype=torch.float32)
    chunks = wrist.expand(3, H, 20).clone()
    chunks[1, :, 2] += torch.linspace(0.0, 0.1, H)  # rises 10 cm
    chunks[2, :, 0] += torch.linspace(0.0, 0.1, H)  # moves 10 cm in x
    scores = SimulatorChunkScorer(env, models["value"])(hist.context(), chunks, hist)
    # env untouched: the next step from here is the same as from a fresh reset
    after, *_ = env.step(wrist.numpy())
    fresh, _ = env.reset(seed=5)
    again, *_ = env.step(wrist.numpy())
    np.testing.assert_array_equal(after["wrist_state"], again["wrist_state"])
    np.testing.assert_array_equal(after["tokens"], again["tokens"])
    # each score is V of the state the chunk really reached, executed independently
    for i in range(3):
        obs, _ = env.reset(seed=5)
        h = LiveHistory(info["window"], iid, indicator=1)
        for a in chunks[i].numpy():
            h.push(obs)
            obs, *_ = env.step(a)
        h.push(obs)
        with torch.no_grad():
            want = float(models["value"](h.context())[0])
        assert scores[i].item() == pytest.approx(want, abs=1e-5)


def test_learned_scorer_shares_the_dynamics_noise_of_a_state(failed):  # noqa: F811
    models, info, env, _, obs, hist = _first_state(failed)
    chunk = torch.as_tensor(obs["wrist_state"], dtype=torch.float32).expand(1, info["window"].chunk, 20)
    scorer = LearnedChunkScorer(models["dynamics"], models["value"], seed=0)
    s = scorer(hist.context(), chunk.expand(4, -1, -1).clone(), hist)
    assert s.shape == (4,) and torch.allclose(s, s[0].expand(4))  # same chunk, same noise: same score


def test_scorer_names_are_checked(failed):  # noqa: F811
    models, info, env, _ = failed
    with pytest.raises(ValueError, match="choose one of"):
        make_chunk_scorer("rollout", models["value"], models["dynamics"], env)
    with pytest.raises(ValueError, match="needs the dynamics"):
        make_chunk_scorer("learned", models["value"])
    with pytest.raises(ValueError, match="needs the env"):
        make_chunk_scorer("simulator", models["value"])
    with pytest.raises(ValueError, match="n_candidates"):
        GuidedActor(models["policy"], info["window"], 0, scorer=None, n_candidates=0)
