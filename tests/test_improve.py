"""The self-improvement pipeline end to end on tiny settings: methods, artifacts, resume, eval, table."""

import json
from pathlib import Path

import pytest

from dgacrl.cli import main
from tests.helpers import record_box_episodes
from tests.test_pretrain import TINY

PROFILE = ["profile.adapt_episodes=2", "profile.adapt_steps=3", "profile.demos=2", "profile.bc_steps=4",
           "profile.iterations=1", "profile.rollouts_per_iter=2", "profile.finetune_steps=3",
           "profile.stage_eval_episodes=1", "profile.eval_episodes=2", "profile.batch_size=8", "threads=1"]


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory):
    root = tmp_path_factory.mktemp("pre")
    record_box_episodes(root / "human", 3, max_steps=80)
    record_box_episodes(root / "human", 1, seed=9, max_steps=20, start_index=3)
    main(["pretrain", f"data={root / 'human'}", f"out={root}", f"hydra.run.dir={root}/hydra", "trainer.max_steps=3",
          "metrics.policy_episodes=0", "metrics.dynamics_windows=16", "metrics.per_object_baseline_steps=0",
          "val_fraction=0.25", *TINY])
    return root / "models.pt"


def _improve(pretrained, out, method, *extra):
    main(["improve", f"method={method}", f"pretrained={pretrained}", f"out={out}", f"cache={out.parent}/cache",
          f"hydra.run.dir={out}/hydra", *TINY, *PROFILE, *extra])
    return json.loads((out / "results.json").read_text())


def test_dgac_run_writes_results_report_and_resumes(pretrained, tmp_path):
    out = tmp_path / "dgac"
    res = _improve(pretrained, out, "dgac", "dgac.delta_v=2.0", "dgac.delta_s=0.0", "profile.probe_states=2")
    assert res["method"] == "dgac" and res["task"] == "box" and res["robot"] == "franka"
    assert set(res["stages"]) == {"bc", "iter1"} and res["eval_episodes"] == 2
    # BC and the last iteration (the final policy) on eval_episodes, the same seeds: the final reuses the last's
    assert res["stages"]["bc"]["episodes"] == res["stages"]["iter1"]["episodes"] == 2
    assert res["final"]["successes"] == res["stages"]["iter1"]["successes"]
    assert 0 <= res["final"]["success_rate"] <= 1 and len(res["final"]["ci95"]) == 2
    d = res["dgac"]
    assert d["failed_states"] >= d["recoverable"] >= d["repaired"] and d["corrections_per_s"] > 0
    if d["failed_states"]:  # thresholds disabled: every failed state of a matching instruction is recoverable
        assert d["recoverable"] == d["failed_states"] and d["repaired"] == d["failed_states"]
    for f in ("report.md", "success.png", "final_policy.pt", "stages.json", "iter1/labels.pt", "iter1/crossfit.pt",
              "iter1/probe.json"):
        assert (out / f).is_file(), f
    iter1 = json.loads((out / "stages.json").read_text())["done"]["iter1"]
    assert iter1["probe"]["states"] == 2 and set(iter1["probe"]["pair_accuracy"]) >= {"v_of_f", "v_of_real"}
    assert iter1["value_crossfit"]["folds"] == 2  # the cross-fitted V (value_folds=2, the default)
    assert "| final |" in (out / "report.md").read_text()
    run_log = (out / "logs" / "run" / "csv" / "metrics.csv").read_text()  # the run on one global step (tests/test_run_log.py)
    assert all(tag in run_log for tag in ("success/bc", "success/iter1_lo", "success/final", "dgac/repaired"))
    # a finished run resumes instantly with the same results; another configuration is refused
    again = _improve(pretrained, out, "dgac", "dgac.delta_v=2.0", "dgac.delta_s=0.0", "profile.probe_states=2",
                     "workers=1")  # a setting that does not change results
    assert again["final"] == res["final"] and again["stages"] == res["stages"]
    assert again["seconds"]["invocations"] == 2 and again["seconds"]["total"] > res["seconds"]["total"]
    # settings that change results are refused on resume, with the difference shown
    with pytest.raises(SystemExit, match="dgac.delta_s=0.0 \\(the run\\) vs 0.3 \\(now\\).*eval_seed="):
        _improve(pretrained, out, "dgac", "dgac.delta_v=2.0", "profile.probe_states=2", "eval_seed=1000100")
    with pytest.raises(SystemExit, match="holds a run with other settings \\(method='dgac'\\)"):
        _improve(pretrained, out, "awr", "profile.probe_states=2")


def test_redo_a_stage_equals_a_fresh_run(pretrained, tmp_path):
    """redo=iter1: the iteration and the final stage run again (their files kept in redone/1, the iteration's
    rollouts dropped from the store) with the results of the fresh run; an interrupted redo is finished by the
    next invocation; a stage the run does not have, or has not reached, is refused before any work."""
    out, args = tmp_path / "run", ("dgac.delta_v=2.0", "dgac.delta_s=0.0")
    fresh = _improve(pretrained, out, "dgac", *args)
    store_before = json.loads((out / "store" / "store.json").read_text())["counts"]
    redone = _improve(pretrained, out, "dgac", *args, "redo=iter1")
    deterministic = ("stages", "final", "eval_episodes", "policy_updates")
    assert {k: redone[k] for k in deterministic} == {k: fresh[k] for k in deterministic}

    def untimed(d):  # DGAC's counts without its timings
        return {k: [untimed(x) for x in v] if isinstance(v, list) else v for k, v in d.items()
                if "second" not in k and k != "corrections_per_s"}

    assert untimed(redone["dgac"]) == untimed(fresh["dgac"]) and redone["dgac"]["failed_states"] > 0
    assert (out / "redone" / "1" / "iter1" / "models.pt").is_file() and (out / "redone" / "1" / "results.json").is_file()
    assert (out / "iter1" / "models.pt").is_file() and not (out / "redo.json").exists()
    assert json.loads((out / "store" / "store.json").read_text())["counts"] == store_before  # no duplicate rollouts
    log = (out / "hydra" / "improve.log").read_text()  # Hydra's job log holds the messages
    assert "[improve] redo: iter1, final run again" in log and "[improve] redo: dropped 2 rollout episodes" in log
    # a redo killed half-way (its record left) is finished by the next plain invocation
    (out / "redo.json").write_text(json.dumps({"stages": ["final"], "aside": "redone/2"}))
    again = _improve(pretrained, out, "dgac", *args)
    assert again["final"] == fresh["final"] and (out / "redone" / "2" / "final_policy.pt").is_file()
    assert not (out / "redo.json").exists()
    with pytest.raises(SystemExit, match="redo='iter2' is not a stage of this run .*choose one of bc, iter1, final"):
        _improve(pretrained, out, "dgac", *args, "redo=iter2")
    with pytest.raises(SystemExit, match="nothing of bc or a later stage to redo"):
        _improve(pretrained, tmp_path / "new", "dgac", *args, "redo=bc")
    assert not (tmp_path / "new" / "stages.json").exists()


def test_report_shows_the_bc_and_final_policies_on_the_same_seeds(pretrained, tmp_path):
    """report.md links a GIF of the BC and of the final policy for each of the first ``gifs`` evaluation seeds; each
    is the episode its evaluation ran on that seed (the GIFs' successes add up to the evaluations'); gifs=0: none."""
    import re

    out = tmp_path / "run"
    res = _improve(pretrained, out, "dgac", "dgac.delta_v=2.0", "dgac.delta_s=0.0", "gifs=2",
                   "profile.stage_eval_episodes=2")
    report = (out / "report.md").read_text()
    links = re.findall(r"!\[(bc|final), seed (\d+): (success|failure)\]\((videos/[^)]+\.gif)\)", report)
    seeds = [str(res["final"]["first_eval_seed"] + i) for i in range(2)]
    assert sorted((p, s) for p, s, _, _ in links) == sorted((p, s) for p in ("bc", "final") for s in seeds)
    for _, _, _, path in links:
        assert (out / path).is_file() and (out / path).read_bytes()[:6] == b"GIF89a"
    won = {p: sum(o == "success" for q, _, o, _ in links if q == p) for p in ("bc", "final")}
    assert won == {"bc": res["stages"]["bc"]["successes"], "final": res["final"]["successes"]}
    assert res["seconds"]["videos"] > 0
    _improve(pretrained, tmp_path / "off", "bc", "gifs=0")
    assert not (tmp_path / "off" / "videos").exists() and ".gif" not in (tmp_path / "off" / "report.md").read_text()


def test_policy_videos_are_skipped_where_the_camera_cannot_render(pretrained, tmp_path, monkeypatch, caplog):
    """Without an OpenGL backend the run goes on without videos (a warning says what to set); nothing is written, so
    a resume on a machine that renders makes them."""
    import logging

    from dgacrl.config import ImproveConfig
    from dgacrl.envs.manip_env import ManipulationEnv
    from dgacrl.improve.loop import policy_videos

    def no_gl(self, *args, **kwargs):
        raise RuntimeError("gladLoadGL error")

    monkeypatch.setattr(ManipulationEnv, "render_camera", no_gl)
    cfg = ImproveConfig(out=str(tmp_path), gifs=1)
    with caplog.at_level(logging.WARNING):
        assert policy_videos(cfg, tmp_path, [("bc", pretrained, 1.0)]) == []
    assert "policy videos skipped" in caplog.text and "MUJOCO_GL" in caplog.text and "gifs=0" in caplog.text
    assert not (tmp_path / "videos").exists()


@pytest.mark.parametrize("method", ["bc", "awr"])
def test_baselines_share_the_loop(pretrained, tmp_path, method):
    res = _improve(pretrained, tmp_path / method, method)
    assert res["method"] == method
    assert ("iter1" in res["stages"]) == (method != "bc")
    assert "dgac" not in res


def test_eval_and_table(pretrained, tmp_path, capsys):
    out = tmp_path / "bc"
    _improve(pretrained, out, "bc")
    main(["eval", f"run={out}", "episodes=2", "seed=1000000", f"hydra.run.dir={out}/h2"])
    ev = json.loads((out / "eval_1000000.json").read_text())
    assert set(ev) >= {"success_rate", "ci95", "episodes", "seed"} and ev["episodes"] == 2
    with pytest.raises(SystemExit, match="overlaps the training seeds"):
        main(["eval", f"run={out}", "seed=5", f"hydra.run.dir={out}/h3"])
    import tools.make_table as make_table

    table = make_table.main([str(tmp_path)])
    assert "| bc |" in table and "box/franka" in table


def test_bad_improve_config(tmp_path):
    with pytest.raises(SystemExit, match="Unknown method='sac'"):
        main(["improve", "method=sac", f"out={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    with pytest.raises(SystemExit, match="dgac.delta_s must be in"):
        main(["improve", "dgac.delta_s=3", f"out={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    with pytest.raises(SystemExit, match="eval_seed=10 overlaps"):
        main(["improve", "eval_seed=10", f"out={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    # refused before any stage runs (before, only after iteration 1's rollouts / after BC)
    for arg, msg in (("dgac.n_candidates=0", "dgac.n_candidates must be"), ("dgac.top_k=0", "dgac.top_k must be"),
                     ("dgac.batch_size=0", "dgac.batch_size must be"), ("execute=99", "execute must be null"),
                     ("execute=0", "execute must be null")):
        with pytest.raises(SystemExit, match=msg):
            main(["improve", arg, f"out={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    assert not (tmp_path / "stages.json").exists()


def test_run_identity_takes_new_profile_settings_at_their_defaults(tmp_path):
    """A run made before a profile setting existed resumes when the setting is at its default; other values
    of it, like any identity change, are refused."""
    from dataclasses import asdict

    from dgacrl.config import ProfileSchema
    from dgacrl.improve.loop import Stages

    profile = asdict(ProfileSchema())
    config = {"task": "box", "robot": "franka", "method": "dgac", "seed": 0, "profile": profile, "model": None,
              "dgac_scorer": None, "value_folds": 2, "cfgrl_label": "paper", "dgac_reference_frame": "failed"}
    old = {**config, "profile": {k: v for k, v in profile.items() if k != "probe_states"}}
    (tmp_path / "stages.json").write_text(json.dumps({"config": old, "done": {}}))
    Stages(tmp_path, config)  # resumes
    with pytest.raises(ValueError, match="holds a run with other settings \\(profile="):
        Stages(tmp_path, {**config, "profile": {**profile, "probe_states": 5}})
    with pytest.raises(ValueError, match="cfgrl_label='paper'"):
        Stages(tmp_path, {**config, "cfgrl_label": "per_step_cost"})
    # entries a run predates compare as what it did then: in-sample V, the absolute reference frame
    legacy = {k: v for k, v in old.items() if k not in ("value_folds", "cfgrl_label", "dgac_reference_frame")}
    (tmp_path / "stages.json").write_text(json.dumps({"config": legacy, "done": {}}))
    Stages(tmp_path, {**config, "value_folds": 1, "dgac_reference_frame": "absolute"})
    with pytest.raises(ValueError, match="dgac_reference_frame='absolute'"):
        Stages(tmp_path, config)


def test_stage_bundles_are_stored_relative_to_the_run(tmp_path):
    """stages.json names a stage's bundle relative to the run: a moved run finds its own models; an old run's
    absolute path is mapped onto the copy's own STAGE/FILE, and one with nothing of its own is refused."""
    import shutil

    from dgacrl.improve.loop import Stages

    config = {"task": "box", "robot": "franka", "method": "dgac", "seed": 0, "profile": None, "model": None}
    run = tmp_path / "run"
    (run / "bc").mkdir(parents=True)
    (run / "bc" / "models.pt").write_bytes(b"x")
    Stages(run, config).finish("bc", {"success_rate": 0.5, "bundle": str(run / "bc" / "models.pt")})
    assert json.loads((run / "stages.json").read_text())["done"]["bc"]["bundle"] == "bc/models.pt"
    moved = tmp_path / "moved"
    shutil.move(run, moved)
    assert Path(Stages(moved, config).done("bc")["bundle"]) == moved / "bc" / "models.pt"
    # a run written with absolute paths, then copied: the copy's own bc/models.pt, never the original's
    state = json.loads((moved / "stages.json").read_text())
    state["done"]["bc"]["bundle"] = "/somewhere/else/bc/models.pt"
    state["done"]["iter1"] = {"bundle": "/somewhere/else/iter1/models.pt"}
    (moved / "stages.json").write_text(json.dumps(state))
    stages = Stages(moved, config)
    assert Path(stages.done("bc")["bundle"]) == moved / "bc" / "models.pt"
    with pytest.raises(FileNotFoundError, match="moved or copied"):
        stages.done("iter1")
