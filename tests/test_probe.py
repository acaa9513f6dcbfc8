"""The counterfactual probe (eval/probe.py, `dgacrl probe`): pure within-state figures on hand-made examples,
the probe end to end on a tiny bundle (CLI, bundle mode) and on the loop's models in memory
(``probe_summary``), and the config's refusals."""

import json
import math

import numpy as np
import pytest

from dgacrl.cli import main
from dgacrl.config import ProbeConfig
from dgacrl.eval import probe as P
from tests.helpers import record_box_episodes
from tests.test_pretrain import TINY


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """A 3-step tiny pretrained bundle and its 4-episode hand corpus (as tests/test_improve.py builds)."""
    root = tmp_path_factory.mktemp("probe")
    record_box_episodes(root / "human", 3, max_steps=60)
    main(["pretrain", f"data={root / 'human'}", f"out={root}", f"hydra.run.dir={root}/hydra", "trainer.max_steps=3",
          "metrics.policy_episodes=0", "metrics.dynamics_windows=16", "metrics.per_object_baseline_steps=0",
          "val_fraction=0.34", *TINY])
    return root


def test_pair_accuracy_counts_pairs_with_different_outcomes():
    score = np.array([[0.9, 0.1, 0.5],     # successes {0}, failures {1, 2}: 2 pairs, both right
                      [0.2, 0.8, 0.2],     # successes {0, 2}, failure {1}: 2 pairs, both wrong
                      [0.3, 0.3, 0.0],     # successes {0}, failures {1, 2}: one tie (1/2), one right
                      [0.1, 0.2, 0.3]])    # all fail: no pair
    success = np.array([[1, 0, 0], [1, 0, 1], [1, 0, 0], [0, 0, 0]], bool)
    out = P.pair_accuracy(score, success)
    assert out.pairs == 6 and out.accuracy == pytest.approx((2 + 0 + 1.5) / 6)
    assert P.pair_accuracy(np.array([[np.nan, 0.1, 0.5]]), np.array([[1, 0, 1]], bool)) == (1, 1.0)
    assert math.isnan(P.pair_accuracy(score[3:], success[3:]).accuracy)
    # per class of pair: the first state's candidates are executed, closure, dgac -> its pair (0, 1) is a
    # closure pair, (0, 2) other; the classes split every pair once
    kinds = [["executed", "closure", "dgac"], ["dgac", "dgac", "offset"], ["executed", "offset", "closure"],
             ["executed", "offset", "offset"]]
    classes = P.pair_classes(kinds)
    assert set(classes) == set(P.PAIR_CLASSES)
    got = {c: P.pair_accuracy(score, success, keep) for c, keep in classes.items()}
    assert got["closure"] == (2, 1.0)  # state 0: (0, 1) right; state 2: (0, 2) right
    assert got["dgac_vs_dgac"] == (1, 0.0)  # state 1: dgac 0 (success, 0.2) below dgac 1 (failure, 0.8)
    assert got["other"] == (3, 0.5)  # state 0: (0, 2) right; state 1: (2, 1) wrong; state 2: (0, 1) a tie
    assert sum(g.pairs for g in got.values()) == out.pairs
    assert P.spearman([1, 2, 3, 4], [10, 20, 30, 25]) == pytest.approx(0.8)
    assert math.isnan(P.spearman([1, 1, 1], [1, 2, 3]))


def test_selection_figures_of_dgacs_max_pick():
    """Over states with >= 2 DGAC candidates: the success of the one V(f) ranks first, of a random one, of a
    perfect pick, and how much the max over N adds to V(f)'s optimism over the really reached value."""
    kinds = [["executed", "dgac", "dgac", "dgac"], ["executed", "dgac", "dgac", "dgac"], ["executed", "offset", "dgac", "offset"]]
    v_f = np.array([[9.0, 0.9, 0.1, 0.2], [0.0, 0.1, 0.5, 0.3], [0.0, 0.0, 1.0, 0.0]])
    v_real = np.array([[0.0, 0.5, 0.1, 0.2], [0.0, 0.1, 0.1, 0.1], [0.0, 0.0, 0.0, 0.0]])
    success = np.array([[0, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0]], bool)
    s = P.selection_figures(v_f, v_real, success, kinds)
    assert s.states == 2  # the third state has one DGAC candidate
    assert s.success_selected == pytest.approx(0.5)  # state 0 picks its winner (0.9), state 1 a loser (0.5)
    assert s.success_mean == pytest.approx((1 / 3 + 1 / 3) / 2) and s.success_best == pytest.approx(1.0)
    assert s.optimism_selected == pytest.approx((0.4 + 0.4) / 2)
    assert s.optimism_mean == pytest.approx(((0.4 + 0 + 0) / 3 + (0 + 0.4 + 0.2) / 3) / 2)
    assert s.max_over_n_bias == pytest.approx(s.optimism_selected - s.optimism_mean)
    assert math.isnan(P.selection_figures(v_f[2:], v_real[2:], success[2:], kinds[2:]).success_selected)


def test_probe_chunks_lay_out_executed_perturbed_and_dgac():
    rng = np.random.default_rng(0)
    executed = np.zeros((4, 20), np.float32)
    executed[:, 9] = executed[:, 19] = 1.0  # closed
    chunks, kinds = P.probe_chunks(executed, np.ones((4, 4, 20)), 8, rng)
    assert kinds == ["executed", "offset", "offset", "closure", "dgac", "dgac", "dgac", "dgac"]
    assert chunks.shape == (8, 4, 20) and np.array_equal(chunks[0], executed) and (chunks[4:] == 1).all()
    shift = np.linalg.norm(chunks[1, -1, 0:3] - executed[-1, 0:3])
    assert P.OFFSET_RANGE[0] - 1e-6 <= shift <= P.OFFSET_RANGE[1] + 1e-6
    assert np.allclose(chunks[1, :, 0:3], chunks[1, :, 10:13])  # both hand slots move together
    assert (chunks[3][:, [9, 19]] == 0).all() and np.array_equal(chunks[3][:, :9], executed[:, :9])
    _, kinds = P.probe_chunks(executed, None, 3, rng)  # no reference: perturbations only
    assert kinds == ["executed", "offset", "offset"]
    # DGAC's own choice: every row but the executed one is a composed candidate (dgac_candidates=k-1)
    chunks, kinds = P.probe_chunks(executed, np.ones((7, 4, 20)), 8, rng)
    assert kinds == ["executed"] + ["dgac"] * 7 and (chunks[1:] == 1).all()


def _check_result(res: dict, states: int, k: int):
    assert res["states"] == states and res["candidates_per_state"] == k
    assert 0 <= res["pairs"] <= states * (k // 2) * (k - k // 2)
    for name in ("v_of_f", "v_of_real"):
        acc = res["pair_accuracy"][name]
        assert (acc is None or (isinstance(acc, float) and math.isnan(acc))) if res["pairs"] == 0 else 0 <= acc <= 1
    d = res["dynamics"]
    for name in ("error_true", "error_other_same_state", "copy_last"):
        assert 0 <= d[name] < 1.0, (name, d[name])  # metres
    assert set(res["groups"]) <= {"object", "effector"} and "object" in res["groups"]
    assert sum(res["candidates_by_kind"].values()) == states * k and res["candidates_by_kind"]["executed"] == states
    assert res["replay_exact"] == states  # replaying the recorded chunk from the snapshot is exact
    assert res["seconds"] > 0


def test_probe_bundle_end_to_end(tiny, tmp_path):
    out = tmp_path / "probe.json"
    main(["probe", f"bundle={tiny / 'models.pt'}", f"data={tiny / 'human'}", "states=3", "candidates=4",
          "per_episode=2", f"out={out}", f"hydra.run.dir={tmp_path}/hydra"])
    res = json.loads(out.read_text())
    _check_result(res, 3, 4)
    assert res["settings"]["bundle"] == str(tiny / "models.pt") and res["settings"]["seed"] == 5_000_000
    assert res["settings"]["dgac_candidates"] == 2  # the default: half


def test_probe_of_dgacs_own_choice(tiny, tmp_path):
    """``dgac_candidates=candidates-1``: where DGAC retrieves a reference, every candidate but the executed
    chunk is one of DGAC's composed ones, so the probe's pairs are the choice DGAC makes."""
    out = tmp_path / "probe.json"
    main(["probe", f"bundle={tiny / 'models.pt'}", f"data={tiny / 'human'}", "states=2", "candidates=4",
          "dgac_candidates=3", "per_episode=2", f"out={out}", f"hydra.run.dir={tmp_path}/hydra"])
    res = json.loads(out.read_text())
    _check_result(res, 2, 4)
    assert res["settings"]["dgac_candidates"] == 3 and res["settings"]["dgac"]["n_candidates"] == 3
    sel = res["selection"]
    assert sel["states"] == res["states_with_dgac"]
    if sel["states"]:
        assert sel["success_mean"] <= sel["success_best"] and sel["success_selected"] <= sel["success_best"]
    by_kind = res["candidates_by_kind"]
    assert by_kind["executed"] == 2 and by_kind.get("dgac", 0) == 3 * res["states_with_dgac"]
    assert by_kind.get("dgac", 0) + by_kind.get("offset", 0) + by_kind.get("closure", 0) == 6


def test_probe_dump_keeps_what_v_scored(tiny, tmp_path):
    """``dump=FILE``: per state V's inputs of the reached and the predicted states; V of them reproduces the
    probe's own ``v_of_real`` / ``v_of_f`` (what tools/value_ranking.py relies on)."""
    import torch

    from dgacrl import keys
    from dgacrl.train.bundle import load_bundle

    dump = tmp_path / "dump.pt"
    main(["probe", f"bundle={tiny / 'models.pt'}", f"data={tiny / 'human'}", "states=2", "candidates=3",
          "per_episode=2", f"out={tmp_path / 'p.json'}", f"dump={dump}", f"hydra.run.dir={tmp_path}/hydra"])
    data = P.load_dump(dump)
    assert len(data["records"]) == 2 and data["settings"]["states"] == 2
    value = load_bundle(tiny / "models.pt")[0]["value"].eval()
    for r in data["records"]:
        assert r["success"].shape == (3,) and len(r["kinds"]) == 3
        for which, saved in (("reached", r["v_of_real"]), ("predicted", r["v_of_f"])):
            s = r[which]
            with torch.no_grad():
                v = value.predict_from(s[keys.TOKENS], s[keys.TOKEN_MASK], s[keys.POINTS], s[keys.POINT_VISIBLE],
                                       s[keys.WRIST], instruction_id=s.get(keys.INSTRUCTION_ID), lang=s.get(keys.LANG))
            assert torch.allclose(v.float(), saved.float(), atol=1e-4), which
    (tmp_path / "bad.pt").write_bytes(b"not a dump")
    with pytest.raises(ValueError, match="dump=FILE"):
        P.load_dump(tmp_path / "bad.pt")


def test_probe_summary_on_the_loop_models(tiny, monkeypatch):
    """What the loop calls per iteration: the models in memory, D_succ episodes, the Franka env (episodes
    cut to 40 steps to keep the test short)."""
    from dgacrl.config import ImproveConfig
    from dgacrl.data.episode import list_episodes, load_episode
    from dgacrl.envs import make_env
    from dgacrl.improve import run_setup
    from dgacrl.train.bundle import load_bundle

    monkeypatch.setattr(run_setup, "run_env", lambda cfg, info: make_env(cfg.task, cfg.robot, task_kwargs={"max_steps": 40}, obs={
        "history": info["window"].history, "n_points": info["config"].shapes.n_points}))
    models, info = load_bundle(tiny / "models.pt")
    succ = [load_episode(p) for p in list_episodes(tiny / "human")]
    res = P.probe_summary(ImproveConfig(out=str(tiny)), models, info, succ, guidance=1.0, states=1, candidates=3)
    _check_result(json.loads(json.dumps(res)), 1, 3)


def test_bad_probe_config(tiny, tmp_path):
    run = tmp_path / "run"
    with pytest.raises(ValueError, match="stages.json is missing"):
        ProbeConfig(run=str(run)).validate()
    run.mkdir()
    (run / "stages.json").write_text("{}")
    with pytest.raises(ValueError, match="has no iteration with DGAC's models"):
        ProbeConfig(run=str(run)).validate()
    (run / "iter1").mkdir()
    (run / "iter1" / "fv.pt").write_text("")
    with pytest.raises(ValueError, match=r"iteration=3 is not in run=.*it has iterations \[1\]"):
        ProbeConfig(run=str(run), iteration=3).validate()
    ProbeConfig(run=str(run), iteration=1).validate()
    with pytest.raises(ValueError, match="states must be an integer >= 1"):
        ProbeConfig(run=str(run), states=0).validate()
    with pytest.raises(ValueError, match="candidates must be an integer >= 2"):
        ProbeConfig(run=str(run), candidates=1).validate()
    with pytest.raises(ValueError, match="seed must be an integer >= 1000000"):
        ProbeConfig(run=str(run), seed=5).validate()
    ProbeConfig(run=str(run), iteration=1, candidates=8, dgac_candidates=7).validate()
    for bad in (0, 8, 2.5, True):
        with pytest.raises(ValueError, match=r"dgac_candidates must be null .* 1\.\.candidates-1=7"):
            ProbeConfig(run=str(run), iteration=1, candidates=8, dgac_candidates=bad).validate()
    with pytest.raises(ValueError, match="give either run=DIR"):
        ProbeConfig().validate()
    with pytest.raises(ValueError, match="bundle= needs data=DIR"):
        ProbeConfig(bundle=str(tiny / "models.pt")).validate()
    with pytest.raises(ValueError, match="takes an instruction parameter"):
        ProbeConfig(bundle=str(tiny / "models.pt"), data=str(tiny / "human"), task="push").validate()
    with pytest.raises(SystemExit, match="dgacrl probe: candidates must be"):
        main(["probe", f"run={run}", "candidates=1", f"hydra.run.dir={tmp_path}/hydra"])
