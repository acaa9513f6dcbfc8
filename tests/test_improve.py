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


def test_notebook_opens_a_run(pretrained, tmp_path):
    """notebooks/inspect_run.ipynb executes on a finished tiny DGAC run."""
    import os
    from pathlib import Path

    import nbformat
    from nbclient import NotebookClient

    out = tmp_path / "nb_run"
    _improve(pretrained, out, "dgac", "dgac.delta_v=2.0", "dgac.delta_s=0.0")
    nb = nbformat.read(Path(__file__).parents[1] / "notebooks" / "inspect_run.ipynb", as_version=4)
    os.environ["DGACRL_RUN"] = str(out)
    try:
        before = sorted(p.name for p in out.iterdir())
        NotebookClient(nb, timeout=300, kernel_name="python3").execute()
        assert sorted(p.name for p in out.iterdir()) == before  # it writes nothing into the run
    finally:
        del os.environ["DGACRL_RUN"]
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    text = "".join(o.get("text", "") for o in outputs)
    assert "dgac on box/franka" in text and "D_repair:" in text
    images = sum("image/png" in o.get("data", {}) for o in outputs)
    assert images >= 3, f"{images} inline figures"  # success curve, loss curve, advantages (+ the repair)
    gifs = sum("image/gif" in o.get("data", {}) for o in outputs)
    assert gifs == len(json.loads((out / "videos" / "videos.json").read_text())["videos"]) >= 2  # BC and final



def test_table_separates_variants_and_refuses_duplicate_seeds(tmp_path):
    import tools.make_table as make_table

    def run(name, method, seed, init, successes):
        d = tmp_path / name
        d.mkdir()
        res = {"task": "box", "robot": "franka", "method": method, "seed": seed, "policy_init": init,
               "eval_episodes": 10, "stages": {"bc": {"success_rate": 0.2}}, "final": {"successes": successes}}
        (d / "results.json").write_text(json.dumps(res))
        return str(d)

    runs = [run("a", "dgac", 0, "pretrained", 1), run("b", "dgac", 0, "previous", 3), run("c", "bc", 0, "pretrained", 2)]
    table = make_table.main(runs)
    assert "| dgac | 10.0" in table and "| dgac (policy_init=previous) | 30.0" in table and "| bc | 20.0" in table
    with pytest.raises(SystemExit, match="two runs of dgac on box/franka with seed 0"):
        make_table.main([*runs, run("d", "dgac", 0, "pretrained", 5)])


def test_dgac_ground_truth_tool(pretrained, tmp_path):
    """tools/dgac_ground_truth.py restores failed states of a finished run and executes the original chunk
    and DGAC's max / median / min / random candidates in the simulator."""
    import tools.dgac_ground_truth as gt

    out = tmp_path / "gt_run"
    _improve(pretrained, out, "dgac", "dgac.delta_v=2.0", "dgac.delta_s=0.0")
    res = gt.main([str(out), "--iteration", "1", "--episodes", "2", "--others", "1", "--delta-v", "2.0",
                   "--delta-s", "0.0", "--max-states", "2", "--seed", "3000000", "--out", str(tmp_path / "gt.json")])
    saved = json.loads((tmp_path / "gt.json").read_text())
    assert saved["all"]["states"] == len(saved["rows"]) == len(res["rows"]) <= 2
    assert saved["failed_states"] >= saved["recoverable_states"]
    for row in saved["rows"]:
        assert set(row["variants"]) == set(gt.VARIANTS)
        assert row["variants"]["original"]["pred_value"] is None
        assert row["replay_exact"]  # restoring the snapshot and replaying the policy's chunk is exact
        assert all(isinstance(v["success"], bool) for v in row["variants"].values())
        assert all(-1.5 <= v["real_value"] <= 1.5 for v in row["variants"].values())
    again = gt.main([str(out), "--summarize", str(tmp_path / "gt.json")])  # the figures again, from the rows
    figures = {k: v for k, v in again.items() if k != "rows"}  # (json: NaN figures compare equal as text)
    assert json.dumps(figures, sort_keys=True) == json.dumps({k: saved[k] for k in figures}, sort_keys=True)
    assert set(figures) == {"all", "recoverable"}
    with pytest.raises(FileNotFoundError, match="has no iteration 3"):
        gt.main([str(out), "--iteration", "3"])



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


def test_value_ranking_tool_on_a_probe_dump(pretrained, tmp_path, capsys):
    """tools/value_ranking.py end to end: a tiny DGAC run, its probe dump, value models re-trained and scored."""
    import tools.value_ranking as value_ranking

    out = tmp_path / "run"
    _improve(pretrained, out, "dgac", "dgac.delta_v=2.0", "dgac.delta_s=0.0")
    dump = tmp_path / "dump.pt"
    main(["probe", f"run={out}", "iteration=1", "states=1", "candidates=3", "per_episode=1", "workers=1",
          f"out={tmp_path / 'probe.json'}", f"dump={dump}", f"hydra.run.dir={tmp_path}/hp"])
    capsys.readouterr()
    assert value_ranking.main([str(out), "--iteration", "1", "--dump", str(dump), "--steps", "2", "--ensemble", "2",
                               "--feature-baseline", "--wrist-variants",
                               "--set", "relative_effector=false,point_frames=null"]) == 0
    text = capsys.readouterr().out
    for row in ("| dump (the probe's V) |", "| init (bc), no fine-tuning |", "| feature MLP", "the real wrist |",
                "| 2 steps, td 10, {'relative_effector': False, 'point_frames': None}, mean of 2 seeds |"):
        assert row in text, row


def _filtered_episodes(data: str) -> int:
    """The episode count of a study row's ``data`` ("N episodes, M windows")."""
    return int(data.split(" episodes")[0])


def test_extraction_study_tool_reextracts_an_iteration(pretrained, tmp_path, capsys):
    """tools/extraction_study.py end to end on a tiny policy_init=previous run: the start policy, the demo-only
    control and a CFGRL label are re-extracted, DGAC redone with another gate, all evaluated on tuning seeds;
    the run's own labels and store stay as they were."""
    import tools.extraction_study as study
    from dgacrl.seeds import TUNE_SEED_BASE

    out = tmp_path / "run"
    _improve(pretrained, out, "dgac", "policy_init=previous")
    labels = (out / "iter1" / "labels.pt").read_bytes()
    table = tmp_path / "study.json"
    capsys.readouterr()
    assert study.main([str(out), "--iteration", "1", "--variants", "start,bc_demos,bc_repair,bc_failed,outcome",
                       "--episodes", "2", "--steps", "2", "--guidance", "1.0,1.5", "--demo-fraction", "0.5",
                       "--set", "dgac.delta_s=0", "--set", "dgac.delta_v=2", "--trainer-set", "ema_decay=0.9",
                       "--branch-losses", "--json", str(table)]) == 0
    res = json.loads(table.read_text())
    assert [(r["variant"], r["guidance"]) for r in res["rows"]] == [
        ("start", 1.0), ("bc_demos", 1.0), ("bc_repair", 1.0), ("bc_failed", 1.0), ("outcome", 1.0), ("outcome", 1.5)]
    rows = {r["variant"]: r for r in res["rows"]}
    assert f"{res['repair']['repaired']} repaired windows" in rows["bc_repair"]["data"]
    assert f"{res['repair']['failed_states']} failed windows" in rows["bc_failed"]["data"]
    assert set(rows["outcome"]["branch_losses"]) >= {"demo/I=1", "demo/I=0", "demo/I=null"}
    assert all(v >= 0 for v in rows["outcome"]["branch_losses"].values())
    assert res["trainer_overrides"] == ["ema_decay=0.9"]
    assert all(r["episodes"] == 2 and 0 <= r["successes"] <= 2 for r in res["rows"])
    assert res["first_seed"] == TUNE_SEED_BASE and res["repair"]["failed_states"] >= res["repair"]["recoverable"]
    assert res["dgac_overrides"] == ["dgac.delta_s=0", "dgac.delta_v=2"]
    assert (out / "iter1" / "labels.pt").read_bytes() == labels
    assert "| outcome | 1.5 |" in capsys.readouterr().out
    # V2's repairs (the retrieved reference's own chunk) as supervision: every recoverable state is repaired
    assert study.main([str(out), "--iteration", "1", "--variants", "bc_repair", "--repair-method", "v2", "--episodes",
                       "1", "--steps", "2", "--set", "dgac.delta_s=0", "--set", "dgac.delta_v=2",
                       "--json", str(table)]) == 0
    res = json.loads(table.read_text())
    assert res["repair"]["repaired"] == res["repair"]["recoverable"] == res["repair"]["failed_states"]
    assert res["repair_method"] == "v2"
    # the expert oracle at every 3rd failed frame, and the distance of the run's repairs to the expert's chunks
    assert study.main([str(out), "--iteration", "1", "--variants", "bc_repair", "--oracle", "expert",
                       "--oracle-resume", "state", "--oracle-stride", "3", "--compare-oracle", "--episodes", "1",
                       "--steps", "2", "--json", str(table)]) == 0
    res = json.loads(table.read_text())
    assert res["repair"]["oracle"] == "expert" and res["repair"]["resume"] == "state"
    assert res["repair"]["corrected"] >= 1 and res["repair"]["recovered"] <= res["repair"]["corrected"]
    assert f"{res['repair']['corrected']} repaired windows" in res["rows"][0]["data"]
    d = res["oracle_distance"]
    assert d["repaired_states"] == res["repair"]["corrected"] and d["repair_to_expert_cm"] < 1e-4  # its own chunks
    assert d["own_to_expert_all_cm"] >= 0
    with pytest.raises(ValueError, match="unknown variant"):
        study.parse_variants("start,oracle")
    # more of the loop's own data: 2 extra rollouts in memory; the store is not touched
    store_files = sorted(p.name for p in (out / "store").rglob("*"))
    assert study.main([str(out), "--iteration", "1", "--variants", "filtered,contrast", "--extra-rollouts",
                       "2", "--episodes", "1", "--steps", "2", "--guidance", "2.0", "--json", str(table)]) == 0
    res = json.loads(table.read_text())
    assert res["extra_rollouts"]["episodes"] == 2
    assert [(r["variant"], r["guidance"]) for r in res["rows"]] == [("filtered", 1.0), ("contrast", 2.0)]
    assert res["rows"][1]["data"].startswith(f"{_filtered_episodes(rows['bc_demos']['data'])} demos vs ")
    from dgacrl.eval.probe import load_iteration

    stored_succ = len(load_iteration(out, 1)[4])  # demos + the run's successful rollouts
    assert _filtered_episodes(res["rows"][0]["data"]) == stored_succ + res["extra_rollouts"]["successes"]
    assert sorted(p.name for p in (out / "store").rglob("*")) == store_files
    with pytest.raises(SystemExit, match="stored repairs"):
        study.main([str(out), "--iteration", "1", "--variants", "paper", "--extra-rollouts", "1", "--episodes", "1"])
    # tools/ema_warmup_check.py: BC from the pretrained bundle on the run's demos, averaged, on tuning seeds
    import tools.ema_warmup_check as ema

    check = tmp_path / "ema.json"
    assert ema.main([str(out), "--pretrained", str(pretrained), "--steps", "3", "--episodes", "1",
                     "--json", str(check)]) == 0
    res = json.loads(check.read_text())
    assert res["ema_decay"] == 0.999 and res["ema_warmup"] and res["episodes"] == 1 and res["first_seed"] >= TUNE_SEED_BASE
    assert ema.main([str(out), "--pretrained", str(pretrained), "--steps", "2", "--episodes", "1", "--demos", "1",
                     "--policy-set", "indicator_in_time=true", "--json", str(check)]) == 0
    res = json.loads(check.read_text())
    assert res["demos"] == 1 and res["policy_overrides"] == {"indicator_in_time": True}
    with pytest.raises(SystemExit, match="--demos must be"):
        ema.main([str(out), "--pretrained", str(pretrained), "--demos", "0"])
