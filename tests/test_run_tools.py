"""The analysis tools and the notebook on finished tiny runs of the pipeline (tests/test_improve.py's settings):
tools/extraction_study.py, tools/value_ranking.py, tools/dgac_ground_truth.py, tools/ema_warmup_check.py,
tools/make_table.py and notebooks/inspect_run.ipynb. A module of its own so that the test processes share the work."""

import json

import pytest

from dgacrl.cli import main
from tests.test_improve import _improve, pretrained  # noqa: F401  (the module's tiny pretrained bundle)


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



def test_value_and_dynamics_ranking_tools_on_a_probe_dump(pretrained, tmp_path, capsys):
    """tools/value_ranking.py and tools/dynamics_ranking.py end to end: a tiny DGAC run, its probe dump, value
    models re-trained and scored; f re-trained (with more episodes), the dump re-predicted and written again."""
    import tools.dynamics_ranking as dynamics_ranking
    import tools.value_ranking as value_ranking

    out = tmp_path / "run"
    _improve(pretrained, out, "dgac", "dgac.delta_v=2.0", "dgac.delta_s=0.0")
    dump = tmp_path / "dump.pt"
    main(["probe", f"run={out}", "iteration=1", "states=1", "candidates=3", "per_episode=1", "workers=1",
          f"out={tmp_path / 'probe.json'}", f"dump={dump}", f"hydra.run.dir={tmp_path}/hp"])
    capsys.readouterr()
    assert value_ranking.main([str(out), "--iteration", "1", "--dump", str(dump), "--steps", "2", "--ensemble", "2",
                               "--feature-baseline", "--wrist-variants", "--kinematic",
                               "--set", "relative_effector=false,point_frames=null"]) == 0
    text = capsys.readouterr().out
    for row in ("| dump (the probe's V) |", "| init (bc), no fine-tuning |", "| feature MLP", "the real wrist |",
                "| iteration's V on the kinematic prediction", "| feature MLP on the kinematic prediction |",
                "| 2 steps, td 10, {'relative_effector': False, 'point_frames': None}, mean of 2 seeds |"):
        assert row in text, row
    assert "V(f), closure (" in text and "V(f), dgac_vs_dgac (" in text  # the per-class columns

    new = tmp_path / "dump_f.pt"
    human = pretrained.parent / "human"  # the tiny human corpus: more episodes for f
    assert dynamics_ranking.main([str(out), "--iteration", "1", "--dump", str(dump), "--steps", "0,2",
                                  "--data", str(human), "--set", "visual_weight=10", "--out", str(new)]) == 0
    text = capsys.readouterr().out
    for row in ("| dump (f as the probe had it) |", "| f + 0 steps |", "| f + 2 steps (+ 1 data dirs), {'visual_weight': 10} |",
                "closure of a least-squares line"):
        assert row in text, row
    from dgacrl.eval.probe import load_dump

    old_records, new_records = load_dump(dump)["records"], load_dump(new)["records"]
    assert len(new_records) == len(old_records) and "dynamics_ranking" in load_dump(new)["settings"]
    assert new_records[0]["predicted"]["tokens"].shape == old_records[0]["predicted"]["tokens"].shape
    assert value_ranking.main([str(out), "--iteration", "1", "--dump", str(new), "--steps", ""]) == 0
    with pytest.raises(SystemExit, match="only .*visual_weight.* can change"):
        dynamics_ranking.main([str(out), "--dump", str(dump), "--steps", "0", "--set", "width=64"])
    with pytest.raises(SystemExit, match="no episodes there"):
        dynamics_ranking.main([str(out), "--dump", str(dump), "--steps", "0", "--data", str(tmp_path / "empty")])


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
    # DGAC redone on the failed states before step 6 alone
    assert study.main([str(out), "--iteration", "1", "--variants", "bc_repair", "--repair-method", "v2", "--episodes",
                       "1", "--steps", "2", "--set", "dgac.delta_s=0", "--set", "dgac.delta_v=2", "--before", "6",
                       "--json", str(table)]) == 0
    early = json.loads(table.read_text())["repair"]
    assert early["before"] == 6 and 0 < early["failed_states"] < res["repair"]["failed_states"]
    assert early["repaired"] == early["failed_states"]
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
    # how exact must a correction be: the expert's chunks moved by 2 cm are 2 cm from the expert's
    assert study.main([str(out), "--iteration", "1", "--variants", "bc_repair", "--oracle", "expert",
                       "--oracle-resume", "state", "--oracle-stride", "3", "--oracle-offset", "2", "--compare-oracle",
                       "--episodes", "1", "--steps", "2", "--json", str(table)]) == 0
    res = json.loads(table.read_text())
    assert res["repair"]["offset_cm"] == 2
    assert res["oracle_distance"]["repair_to_expert_cm"] == pytest.approx(2, abs=1e-3)
    # the best correction the reference bank holds: the successful frame whose moved chunk is nearest the expert's
    assert study.main([str(out), "--iteration", "1", "--variants", "bc_repair", "--oracle", "reference",
                       "--oracle-resume", "state", "--oracle-stride", "3", "--compare-oracle", "--episodes", "1",
                       "--steps", "2", "--json", str(table)]) == 0
    res = json.loads(table.read_text())
    assert res["repair"]["oracle"] == "reference" and res["oracle_distance"]["repair_to_expert_cm"] >= 0
    with pytest.raises(SystemExit, match="--oracle-resume state"):
        study.main([str(out), "--iteration", "1", "--variants", "bc_repair", "--oracle", "reference", "--episodes", "1"])
    # a correction planned without the expert: the adaptation controller's pre-contact motion to the afforded contact
    assert study.main([str(out), "--iteration", "1", "--variants", "bc_repair", "--oracle", "planner",
                       "--oracle-stride", "3", "--compare-oracle", "--episodes", "1", "--steps", "2",
                       "--planner-set", "clearance=0.001", "--json", str(table)]) == 0
    res = json.loads(table.read_text())
    rep = res["repair"]
    assert rep["oracle"] == "planner" and rep["controller"] == "planner" and rep["planner"] == {"clearance": 0.001}
    assert rep["resume"] is None  # the planner does not resume the expert
    base = [str(out), "--iteration", "1", "--variants", "bc_repair"]
    with pytest.raises(SystemExit, match="not PreContactConfig settings"):
        study.main([*base, "--oracle", "planner", "--planner-set", "hover_height=1"])
    with pytest.raises(SystemExit, match="add --oracle planner"):
        study.main([*base, "--oracle", "expert", "--planner-set", "clearance=0.001"])
    assert rep["corrected"] + rep["unplanned"] <= rep["states"] and rep["corrected"] >= 1
    # without the rise to a safe height the planned approach is the scripted expert's own (hover 10 cm, 3.5 cm/step)
    assert res["oracle_distance"]["repair_to_expert_cm"] < 0.5
    # full DAgger: the expert at every 3rd frame of every rollout, successful ones too, never at a demo's frame
    import torch

    from dgacrl.data.windows import EpisodeWindows
    from dgacrl.eval.probe import load_iteration
    from dgacrl.improve.iteration import failed_frames

    _, _, info, _, succ, fail = load_iteration(out, 1)
    win = EpisodeWindows(succ + fail, info["window"], info["vocab"])
    frames = study.rollout_frames(win, 3)
    demo = torch.tensor([m.get("source") == "demo" for m in win.metas])  # per episode
    assert len(frames) and not demo[win.frame_episode[frames]].any() and (win.frame_step[frames] % 3 == 0).all()
    own_success = win.ep_success & ~demo
    assert len(frames) > len(failed_frames(win, 3)) or not own_success.any()  # successful rollouts count too
    assert study.main([str(out), "--iteration", "1", "--variants", "bc_repair", "--oracle", "expert",
                       "--oracle-resume", "state", "--oracle-stride", "3", "--oracle-episodes", "rollouts",
                       "--episodes", "1", "--steps", "2", "--json", str(table)]) == 0
    res = json.loads(table.read_text())
    assert res["repair"]["episodes"] == "rollouts" and res["repair"]["states"] == len(frames)
    with pytest.raises(ValueError, match="unknown variant"):
        study.parse_variants("start,oracle")
    # the reference oracle is the nearest of every successful frame's moved chunk
    from dgacrl import keys
    from dgacrl.dgac import DGACConfig, DGACTransform
    from dgacrl.improve.oracle import chunk_pose_distance

    cfg, models, *_ = load_iteration(out, 1)
    states = failed_frames(win, 3)[:2]
    target = win.__getitems__(states)[keys.ACTION_CHUNK] + 0.05  # any chunks stand in for the expert's
    best = study.nearest_reference_chunks(cfg, models, win, states, target, "object")
    bank = torch.nonzero(win.ep_success[win.frame_episode]).squeeze(-1)
    tr = DGACTransform(models["policy"], models["dynamics"], models["value"], DGACConfig.from_schema(
        cfg.dgac, reference_frame="object", candidate_source="references")).set_reference(win.__getitems__(bank))
    for i, s in enumerate(states.tolist()):
        moved = tr.reference_chunk(win.__getitems__([s] * len(bank)), torch.arange(len(bank)))
        gaps = chunk_pose_distance(moved, target[i : i + 1].expand(len(bank), -1, -1))
        assert float(chunk_pose_distance(best[i : i + 1], target[i : i + 1])) == pytest.approx(float(gaps.min()),
                                                                                            abs=1e-6)
    # tools/candidate_reach.py: how near DGAC's candidates and its retrieved references come to the expert's chunk
    import tools.candidate_reach as reach

    assert reach.main([str(out), "--iteration", "1", "--candidates", "3", "--frames", "failed,object", "--w",
                       "0.1:1", "--top-k", "2,all", "--before", "1000", "--json", str(table)]) == 0
    res = json.loads(table.read_text())
    assert res["before"] == 1000 and res["failed_states"] == len(failed_frames(win, cfg.profile.repair_stride))
    assert res["distance"] == "position"
    assert res["failed_states"] >= 1 and res["bank"] >= 1 and res["retrieval_frame"] == "object"
    assert [r["source"].split(",")[1].strip() for r in res["candidates"][:2]] == ["reference_frame=failed",
                                                                                  "reference_frame=object"]
    assert [r["source"].split(": ")[-1] for r in res["candidates"][2:]] == ["moved chunk", "policy under it"]
    for r in res["candidates"]:  # the nearest of N is no farther than their mean, or than the one V picks
        assert 0 <= r["nearest_cm"] <= r["mean_cm"] + 1e-4 and r["nearest_cm"] <= r["selected_cm"] + 1e-4
    by_source = {r["source"].split(":")[0]: r for r in res["retrieval"]}
    assert len(by_source) == 3 and "oracle" in by_source  # top-2, similarity alone, the oracle
    assert all(by_source["oracle"]["mean_cm"] <= r["mean_cm"] + 1e-4 for r in res["retrieval"])  # the nearest
    prof = res["profile"]  # what the failed states are, and where each retrieval's frames lie in their episodes
    assert 0 <= prof["closed_hand"] <= 1 and prof["hand_object_cm"] >= 0 and prof["expert_travel_cm"] >= 0
    assert set(prof["reference_step"]) == {r["source"] for r in res["retrieval"]}
    assert all(0 <= v <= 1 for v in prof["reference_early"].values())
    # the pose distance adds the rotation and the closure: no candidate is nearer by it than by position
    assert reach.main([str(out), "--iteration", "1", "--candidates", "2", "--frames", "object", "--w", "1:1",
                       "--top-k", "all", "--distance", "pose", "--json", str(table)]) == 0
    pose = json.loads(table.read_text())
    assert pose["distance"] == "pose" and pose["own_cm"] >= res["own_cm"] - 1e-4
    # human videos in the reference bank: more frames, the same failed states; the oracle can only come nearer
    human = pretrained.parent / "human"
    assert reach.main([str(out), "--iteration", "1", "--candidates", "2", "--frames", "object", "--w", "1:1",
                       "--top-k", "all", "--distance", "pose", "--bank-human", str(human), "--json", str(table)]) == 0
    more = json.loads(table.read_text())
    assert more["bank_human_episodes"] >= 1 and more["bank"] > pose["bank"]
    assert more["failed_states"] == pose["failed_states"] and more["own_cm"] == pytest.approx(pose["own_cm"])
    oracle = {r["source"].split(":")[0]: r["mean_cm"] for r in more["retrieval"]}["oracle"]
    assert oracle <= {r["source"].split(":")[0]: r["mean_cm"] for r in pose["retrieval"]}["oracle"] + 1e-4
    with pytest.raises(SystemExit, match="--bank-human .*no such directory"):
        reach.main([str(out), "--iteration", "1", "--bank-human", str(tmp_path / "missing")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit, match="--bank-human .*No episodes"):
        reach.main([str(out), "--iteration", "1", "--bank-human", str(tmp_path / "empty")])
    # more of the loop's own data: 2 extra rollouts in memory; the store is not touched
    store_files = sorted(p.name for p in (out / "store").rglob("*"))
    assert study.main([str(out), "--iteration", "1", "--variants", "filtered,contrast", "--extra-rollouts",
                       "2", "--episodes", "1", "--steps", "2", "--guidance", "2.0", "--json", str(table)]) == 0
    res = json.loads(table.read_text())
    assert res["extra_rollouts"]["episodes"] == 2
    assert [(r["variant"], r["guidance"]) for r in res["rows"]] == [("filtered", 1.0), ("contrast", 2.0)]
    assert res["rows"][1]["data"].startswith(f"{_filtered_episodes(rows['bc_demos']['data'])} demos vs ")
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


def test_kinematic_prediction_moves_only_the_hands():
    """value_ranking's prediction without f: the objects stay as at t, the hand (wrist state, effector token and
    effector points) goes to the chunk's last full command a_{t+H-2}."""
    import torch

    import tools.value_ranking as value_ranking
    from dgacrl import keys
    from dgacrl.world_state import effector_points, effector_tokens, is_effector

    def wrist(x):
        w = torch.zeros(20)
        w[:3] = torch.tensor([x, 0.0, 0.1])
        w[3:9] = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])  # identity rotation (6D)
        w[9] = 0.5
        return w

    now = wrist(0.0)
    tokens = torch.zeros(2, 3, 45)
    tokens[:, :2, 0] = torch.tensor([0.3, 0.4])  # two objects
    tokens[:, 2] = torch.as_tensor(effector_tokens(now.numpy()))[0]
    n = len(effector_points(now.numpy()))
    points = torch.zeros(2, 4 + n, 15, 3)
    current = {keys.TOKENS: tokens, keys.POINTS: points, keys.WRIST: now.expand(2, 20).clone()}
    chunks = torch.stack([torch.stack([wrist(0.01 * s) for s in range(10)]),
                          torch.stack([wrist(-0.01 * s) for s in range(10)])])  # [K=2, H=10, 20]
    k = value_ranking.kinematic_state(current, chunks)
    assert torch.equal(k[keys.WRIST], chunks[:, 8])  # a_{t+H-2}
    assert is_effector(k[keys.TOKENS][0]).tolist() == [False, False, True]
    assert torch.equal(k[keys.TOKENS][:, :2], tokens[:, :2])  # the objects do not move
    assert k[keys.TOKENS][0, 2, 0] == pytest.approx(0.08) and k[keys.TOKENS][1, 2, 0] == pytest.approx(-0.08)
    assert torch.equal(k[keys.POINTS][:, :4], points[:, :4]) and torch.equal(k[keys.POINTS][:, -n:, :-1],
                                                                            points[:, -n:, :-1])
    assert torch.allclose(k[keys.POINTS][0, -n:, -1], torch.as_tensor(effector_points(chunks[0, 8].numpy())).float())
    assert torch.equal(current[keys.TOKENS], tokens)  # the input is not changed


def test_analysis_tools_read_the_runs_recorded_settings(tmp_path):
    """``read_run`` (every analysis tool's view of a run) and the probe's ``run_settings`` take the profile and
    the ``dgac`` / trainer / ... settings from ``stages.json``, also for a run made with ``out=`` outside a Hydra
    run directory; a run from before settings were recorded gets the defaults."""
    from dataclasses import replace

    from dgacrl.config import ImproveConfig
    from dgacrl.eval.probe import run_settings as probe_settings
    from dgacrl.improve.loop import read_run, run_settings

    cfg = ImproveConfig(task="box", method="dgac", seed=3, out=str(tmp_path), policy_init="previous", guidance=1.2)
    cfg = replace(cfg, dgac=replace(cfg.dgac, delta_s=0.05, n_candidates=4),
                  profile=replace(cfg.profile, demos=15, bc_steps=3000), trainer=replace(cfg.trainer, lr=3e-4))
    config = {"task": "box", "robot": cfg.robot, "method": "dgac", "seed": 3, "profile": vars(cfg.profile),
              "value_folds": 1, "settings": run_settings(cfg)}
    (tmp_path / "stages.json").write_text(json.dumps({"config": config, "done": {}}))
    got, done = read_run(tmp_path)
    assert (got.seed, got.dgac.delta_s, got.dgac.n_candidates, got.profile.demos, got.profile.bc_steps) == (3, 0.05, 4, 15, 3000)
    assert (got.trainer.lr, got.policy_init, got.guidance, got.value_folds, done) == (3e-4, "previous", 1.2, 1, {})
    assert probe_settings(tmp_path)[0].dgac.delta_s == 0.05 and probe_settings(tmp_path)[2].endswith("stages.json")

    del config["settings"]  # a run recorded before its settings were
    (tmp_path / "stages.json").write_text(json.dumps({"config": config, "done": {}}))
    old, _, source = probe_settings(tmp_path)
    assert old.dgac.delta_s == ImproveConfig().dgac.delta_s and "defaults" in source and old.profile.demos == 15


def test_dgac_value_adapted_swaps_in_the_bc_stages_v(pretrained, tmp_path):
    """``dgac.value``: DGAC runs with the iteration's V (``finetuned``, its cross-fitted folds kept) or with the
    robot-adapted V of the run's BC stage (``adapted``, no cross-fitting); policy and f stay the iteration's."""
    import shutil

    import torch

    from dgacrl.config import ImproveConfig
    from dgacrl.improve.iteration import dgac_inputs
    from dgacrl.train.bundle import load_bundle

    run = tmp_path / "run"
    models = load_bundle(pretrained)[0]
    with torch.no_grad():
        for p in models["value"].parameters():
            p.add_(1.0)  # "fine-tuned": differs from the BC stage's V
    cfg = ImproveConfig(out=str(run))
    crossfit = object()
    assert dgac_inputs(cfg, models, crossfit) == (models, crossfit)
    cfg.dgac.value = "adapted"
    with pytest.raises(FileNotFoundError, match="dgac.value=adapted needs the BC stage's bundle"):
        dgac_inputs(cfg, models, crossfit)
    (run / "bc").mkdir(parents=True)
    shutil.copy(pretrained, run / "bc" / "models.pt")
    got, folds = dgac_inputs(cfg, models, crossfit)
    assert folds is None and got["policy"] is models["policy"] and got["dynamics"] is models["dynamics"]
    bc_value = load_bundle(pretrained)[0]["value"].state_dict()
    assert all(torch.equal(v, bc_value[k]) for k, v in got["value"].state_dict().items())
    assert not torch.equal(next(models["value"].parameters()), next(got["value"].parameters()))
    moved = tmp_path / "moved"
    shutil.move(run, moved)  # a moved run: the tools pass its directory
    assert dgac_inputs(cfg, models, None, moved)[1] is None
    cfg.dgac.value = "start"
    with pytest.raises(ValueError, match="unknown dgac.value='start'"):
        cfg.validate()


def test_bench_rollouts_call_profile_counts_a_plays_calls_and_steps():
    """tools/bench_rollouts.call_profile: the steps a play returns, its Python calls and their time, with the
    TorchRL/TensorDict and linear-layer shares no larger than the whole."""
    import torch

    from tools.bench_rollouts import call_profile

    layer = torch.nn.Linear(4, 4)

    def play(seeds):
        for _ in seeds:
            layer(torch.zeros(1, 4))
        return [(True, 3) for _ in seeds]

    res = call_profile(play, [1, 2])
    assert res["steps"] == 6 and res["calls"] >= 2 and res["calls_per_step"] == round(res["calls"] / 6)
    assert 0 <= res["torchrl_tensordict_s"] <= res["profiled_s"] and 0 <= res["linear_s"] <= res["profiled_s"]
