"""The run's plain-language verdict (eval/report.py): significance by Wilson-interval overlap."""

import pytest

from dgacrl.eval.report import verdict


def _results(bc, final, n_final=50, profile="default"):
    return {"stages": {"bc": {"successes": bc, "episodes": 50, "success_rate": bc / 50}},
            "final": {"successes": final, "success_rate": final / n_final}, "eval_episodes": n_final,
            "profile": profile}


def test_verdict_reads_the_intervals():
    assert "better than its BC start" in verdict(_results(20, 40))
    assert "worse than its BC start" in verdict(_results(40, 20))
    same = verdict(_results(25, 28))
    assert "no significant change" in same and "25/50" in same and "28/50" in same
    quick = verdict(_results(25, 28, profile="quick"))
    assert "quick profile is too small to expect an improvement" in quick and "quick" not in same
    assert verdict({"stages": {}, "final": {"successes": 1}, "eval_episodes": 2}) == ""
    # halved on 50 episodes each: the Wilson intervals overlap (35-61% and 14-37%), the difference's interval does not
    halved = verdict(_results(24, 12))
    assert "worse than its BC start" in halved and "-24 points" in halved


def test_difference_interval_is_newcombes_method_10():
    from dgacrl.eval.stats import difference_interval

    d, lo, hi = difference_interval(48, 80, 56, 70)  # Newcombe (1998), Table II, example (a): 56/70 - 48/80
    assert d == pytest.approx(0.2) and lo == pytest.approx(0.0524, abs=1e-4) and hi == pytest.approx(0.3339, abs=1e-4)
    d, lo, hi = difference_interval(10, 10, 0, 10)
    assert d == -1 and -1 <= lo < hi < 0


def test_final_evaluation_reuses_the_last_stage_only_when_it_is_the_same_evaluation():
    from types import SimpleNamespace

    from dgacrl.improve.loop import last_stage_eval
    from dgacrl.improve.methods import get_method

    ev = {"success_rate": 0.5, "successes": 25, "episodes": 50, "ci95": [0.36, 0.64], "invalid": 0}
    done = {"bc": {**ev, "bundle": "/r/bc/models.pt"}, "iter2": {**ev, "bundle": "/r/iter2/models.pt", "guidance": 1.5}}
    stages = SimpleNamespace(done=done.get)
    p = SimpleNamespace(iterations=2, eval_episodes=50)
    assert last_stage_eval(stages, get_method("dgac"), p, "/r/iter2/models.pt") == ev
    assert last_stage_eval(stages, get_method("bc"), p, "/r/bc/models.pt") == ev
    assert last_stage_eval(stages, get_method("dgac"), p, "/r/bc/models.pt") is None  # another policy
    assert last_stage_eval(stages, get_method("dgac"), SimpleNamespace(iterations=2, eval_episodes=20),
                           "/r/iter2/models.pt") is None  # another number of episodes
    assert last_stage_eval(SimpleNamespace(done=lambda name: None), get_method("bc"), p, "/r/bc/models.pt") is None
