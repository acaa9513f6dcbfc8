"""The two controls of the loop: compute-matched BC and success-filtered BC (improve/methods.py)."""

import json

import pytest
import torch

from dgacrl import keys
from dgacrl.config import ProfileSchema
from dgacrl.data.windows import EpisodeWindows
from dgacrl.eval.probe import load_iteration
from dgacrl.improve.loop import open_store, read_run
from dgacrl.train.bundle import load_bundle
from dgacrl.improve.methods import METHODS, get_method, loop_policy_updates
from tests.test_improve import _improve, pretrained  # noqa: F401  (the module's tiny pretrained bundle)


def test_compute_matched_budget_derives_from_the_profile():
    for bc_steps, iterations in ((1000, 2), (3000, 2), (7, 0), (5, 3)):
        p = ProfileSchema(bc_steps=bc_steps, iterations=iterations)
        assert get_method("bc_matched").bc_steps(p) == loop_policy_updates(p) == bc_steps * (1 + iterations)
        assert all(get_method(m).bc_steps(p) == bc_steps for m in METHODS if m != "bc_matched")
    assert not get_method("bc_matched").loop and get_method("filtered_bc").loop
    assert get_method("filtered_bc").repair is None and get_method("filtered_bc").extraction == "bc"
    assert not get_method("filtered_bc").uses_values  # no f / V work in its iterations
    assert all(get_method(m).uses_values for m in ("dgac", "recap", "awr", "v1", "v5"))


def _steps(ckpt_dir):
    return torch.load(ckpt_dir / "checkpoints" / "last.ckpt", weights_only=False, map_location="cpu")["global_step"]


def test_bc_matched_trains_the_demos_for_the_loops_updates(pretrained, tmp_path):  # noqa: F811
    out = tmp_path / "bcm"
    res = _improve(pretrained, out, "bc_matched")
    assert res["method"] == "bc_matched" and set(res["stages"]) == {"bc"} and "dgac" not in res
    # tests/test_improve.PROFILE: bc_steps=4, iterations=1 -> 4 + 1 x 4 updates, as a dgac run has
    assert res["policy_updates"] == 8 == _steps(out / "bc")
    assert _improve(pretrained, tmp_path / "bc", "bc")["policy_updates"] == 4


def test_filtered_bc_retrains_on_the_successes_only(pretrained, tmp_path):  # noqa: F811
    out = tmp_path / "fbc"
    res = _improve(pretrained, out, "filtered_bc")
    assert res["method"] == "filtered_bc" and set(res["stages"]) == {"bc", "iter1"} and "dgac" not in res
    assert res["policy_updates"] == 8
    it = json.loads((out / "stages.json").read_text())["done"]["iter1"]
    assert it["guidance"] == 1.0  # plain BC: deployed without CFG
    saved = torch.load(out / "iter1" / "labels.pt", weights_only=False)
    assert saved["dgac"] is None and len(saved["relabels"]["index"]) == 0  # no repair
    # no advantage: f and V are neither fine-tuned nor cross-fitted, no window is labeled
    assert saved["labels"] == {} and not (out / "iter1" / "fv.pt").exists()
    assert not (out / "iter1" / "crossfit.pt").exists()
    info = load_bundle(out / "iter1" / "models.pt")[1]
    store = open_store(read_run(out)[0], info)
    try:
        succ = EpisodeWindows(store.episodes("success", require=True), info["window"], info["vocab"])
    finally:
        store.close()
    assert it["windows"] == len(succ)  # D_succ's windows only
    # the analysis tools still open its iteration: f and V are those of the BC stage it started from
    _, models, _, guidance, it_succ, _ = load_iteration(out, 1)
    assert guidance == 1.0 and len(it_succ) == succ.num_episodes
    bc_value = load_bundle(out / "bc" / "models.pt")[0]["value"].state_dict()
    assert all(torch.equal(v, bc_value[name]) for name, v in models["value"].state_dict().items())
    assert _steps(out / "iter1" / "policy") == 4


def test_table_rows_of_the_controls_and_the_scorers(tmp_path):
    import tools.make_table as make_table

    def run(name, method, successes, scorer=None):
        d = tmp_path / name
        d.mkdir()
        res = {"task": "box", "robot": "franka", "method": method, "seed": 0, "policy_init": "previous",
               "eval_episodes": 10, "stages": {"bc": {"success_rate": 0.2}}, "final": {"successes": successes}}
        if scorer:
            res["dgac"] = {"scorer": scorer}
        (d / "results.json").write_text(json.dumps(res))
        return str(d)

    table = make_table.main([run("a", "bc_matched", 2), run("b", "filtered_bc", 3), run("c", "dgac", 4, "learned"),
                             run("d", "dgac", 6, "simulator")])
    assert "| bc_matched (policy_init=previous) | 20.0" in table
    assert "| filtered_bc (policy_init=previous) | 30.0" in table
    assert "| dgac (policy_init=previous) | 40.0" in table
    assert "| dgac (policy_init=previous, scorer=simulator) | 60.0" in table


def test_table_bc_stage_row_pools_each_seeds_bc_stage_once(tmp_path):
    """make_table --bc-stage: a 'bc (BC stage)' row from the loop runs' BC stages evaluated like their final
    policy; two runs of one seed count their shared BC stage once; a stage of fewer episodes is left out."""
    import tools.make_table as make_table

    def run(name, method, seed, bc, final, stage_episodes=10):
        d = tmp_path / name
        d.mkdir()
        res = {"task": "box", "robot": "franka", "method": method, "seed": seed, "eval_episodes": 10,
               "stages": {"bc": {"success_rate": bc / stage_episodes, "successes": bc, "episodes": stage_episodes}},
               "final": {"successes": final}}
        (d / "results.json").write_text(json.dumps(res))
        return str(d)

    runs = [run("a", "dgac", 0, 5, 6), run("b", "filtered_bc", 0, 5, 8), run("c", "dgac", 1, 7, 7),
            run("d", "dgac", 2, 2, 3, stage_episodes=5)]
    table = make_table.main([*runs, "--bc-stage"])
    assert "| bc (BC stage) | 60.0 [" in table and "(12/20; seeds: 50, 70)" in table
    assert table.index("bc (BC stage)") < table.index("| dgac")
    assert "bc (BC stage)" not in make_table.main(runs)
    with pytest.raises(SystemExit, match="BC stages of seed 0 differ"):
        make_table.main([*runs, run("e", "awr", 0, 9, 9), "--bc-stage"])


def test_suite_table_has_an_average_and_labels_the_human_corpus(tmp_path):
    """The suite table (issue 14): one column per task/robot, the average over tasks for the rows that have every
    task, and a run pretrained on another human corpus (``human_mixture``) in a row of its own."""
    import tools.make_table as make_table

    def run(name, task, robot, method, successes, mixture=None):
        d = tmp_path / name
        d.mkdir()
        res = {"task": task, "robot": robot, "method": method, "seed": 0, "eval_episodes": 10,
               "human_mixture": mixture, "stages": {"bc": {"success_rate": 0.1}}, "final": {"successes": successes}}
        (d / "results.json").write_text(json.dumps(res))

    run("a", "box", "franka", "bc", 4, ["all"])
    run("b", "socks", "stretch", "bc", 2, ["all"])
    run("c", "box", "franka", "dgac", 8, ["all"])
    run("d", "socks", "stretch", "dgac", 6, ["all"])
    run("e", "box", "franka", "dgac", 5)
    table = make_table.main([str(tmp_path)])
    lines = table.splitlines()
    assert lines[0] == "| method | box/franka | socks/stretch | average |"
    assert lines[2].startswith("| bc (human_mixture=[all]) | 40.0") and lines[2].endswith("| 30.0 |")
    assert lines[3].startswith("| dgac | 50.0") and lines[3].endswith("| — | — (1 of 2 tasks) |")
    assert lines[4].startswith("| dgac (human_mixture=[all]) | 80.0") and lines[4].endswith("| 70.0 |")


def test_improve_robot_auto_is_the_tasks_robot():
    """``robot=auto`` (the default) resolves to the task's robot, so a multirun over tasks needs no pairing."""
    from dgacrl.config import ImproveConfig

    assert ImproveConfig(out="x").robot == "franka"
    assert ImproveConfig(task="sweep", out="x").robot == "franka"
    assert ImproveConfig(task="socks", out="x").robot == "stretch"
    assert ImproveConfig(task="socks", robot="hand", out="x").robot == "hand"
    with pytest.raises(ValueError, match="Unknown task='fly'"):
        ImproveConfig(task="fly", out="x").validate()


def test_table_curves_pool_the_seeds_per_stage(tmp_path):
    """make_table --figure: each method's success per stage, pooled over its seeds, plotted."""
    import tools.make_table as make_table

    runs = []
    for seed, (bc, it1, final) in enumerate([(2, 3, 4), (4, 5, 8)]):
        d = tmp_path / f"s{seed}"
        d.mkdir()
        res = {"task": "box", "robot": "franka", "method": "dgac", "seed": seed, "eval_episodes": 10,
               "stages": {"bc": {"success_rate": bc / 10, "successes": bc, "episodes": 10},
                          "iter1": {"success_rate": it1 / 10, "successes": it1, "episodes": 10, "rollouts": {}}},
               "final": {"successes": final}}
        (d / "results.json").write_text(json.dumps(res))
        runs.append(d)
    curves = make_table.stage_curves(runs)
    assert curves == {("dgac", "box/franka"): {"bc": [6, 20], "iter1": [8, 20], "final": [12, 20]}}
    png = tmp_path / "curves.png"
    make_table.main([str(tmp_path), "--figure", str(png)])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_controls_in_a_multirun(pretrained, tmp_path):  # noqa: F811
    """``dgacrl improve -m method=bc_matched,filtered_bc``: the controls sweep under Hydra like the other methods."""
    from dgacrl.cli import main
    from tests.test_improve import PROFILE
    from tests.test_pretrain import TINY

    main(["improve", "-m", "method=bc_matched,filtered_bc", f"pretrained={pretrained}", f"cache={tmp_path}/cache",
          f"hydra.sweep.dir={tmp_path}/multi", *TINY, *PROFILE])
    res = [json.loads(p.read_text()) for p in (tmp_path / "multi").rglob("results.json")]
    assert sorted(r["method"] for r in res) == ["bc_matched", "filtered_bc"]


def test_dagger_ceiling_relabels_the_failed_states_with_the_expert(pretrained, tmp_path):  # noqa: F811
    """method=dagger: the scripted expert's chunk at every failed state DGAC would repair goes to D_repair, and the
    policy is re-extracted by plain BC on D_succ and those windows; no f / V work."""
    from dgacrl.improve.iteration import expert_repairs, failed_frames, repair_failed_states
    from dgacrl.improve.oracle import expert_corrections
    from dgacrl.improve.run_setup import run_env

    assert get_method("dagger").loop and not get_method("dagger").uses_values
    out = tmp_path / "dagger"
    res = _improve(pretrained, out, "dagger")
    it = json.loads((out / "stages.json").read_text())["done"]["iter1"]
    assert it["guidance"] == 1.0 and not (out / "iter1" / "fv.pt").exists()
    d = res["dgac"]
    assert d["scorer"] == "expert" and d["repaired"] == d["failed_states"] == d["recoverable"]
    saved = torch.load(out / "iter1" / "labels.pt", weights_only=False)
    assert saved["labels"] == {} and int(saved["relabels"]["repaired"].sum()) == d["repaired"]
    cfg = read_run(out)[0]
    info = load_bundle(out / "iter1" / "models.pt")[1]
    store = open_store(cfg, info)
    try:
        all_set = EpisodeWindows(store.episodes("success", require=True) + store.episodes("fail"),
                                 info["window"], info["vocab"])
        rep = store.repairs()
        # an iteration without failed states leaves no stale D_repair behind (DGAC's repair and the expert's)
        only_succ = EpisodeWindows(store.episodes("success", require=True), info["window"], info["vocab"])
        for repair in (lambda: expert_repairs(cfg, only_succ, store, info),
                       lambda: repair_failed_states(cfg, get_method("dgac"), load_bundle(out / "bc" / "models.pt")[0],
                                                    only_succ, store, info)):
            store.add_repairs(rep, save=False)
            relabels, stats = repair()
            assert stats["failed_states"] == 0 and len(relabels["index"]) == 0 and store.counts()["repair"] == 0
    finally:
        store.close()
    failed = failed_frames(all_set, cfg.profile.repair_stride)
    assert torch.equal(saved["relabels"]["index"], failed) and len(rep) == len(failed)
    succ_frame = torch.nonzero(all_set.ep_success[all_set.frame_episode]).flatten()[:1]
    with pytest.raises(ValueError, match="frames of successful episodes"):  # an analysis tool's own states
        repair_failed_states(cfg, get_method("dgac"), load_bundle(out / "bc" / "models.pt")[0], all_set, None, info,
                             failed=torch.cat([failed[:1], succ_frame]))
    n_succ = int(all_set.ep_success[all_set.frame_episode].sum())
    assert it["windows"] == n_succ + d["repaired"]  # D_succ and the relabeled failed windows
    assert len(failed)  # the tiny policy fails: the stored chunks are the expert's, independently recomputed
    env = run_env(cfg, info)
    try:
        expert = expert_corrections(env, all_set, failed, to_end=False, resume="state")[0]["action_chunk"]
    finally:
        env.close()
    assert torch.allclose(rep[keys.ACTION_CHUNK].float(), expert.float())
    assert torch.equal(rep[keys.ORIGINAL_ACTION], all_set.__getitems__(failed)[keys.ACTION_CHUNK])
    assert not torch.equal(rep[keys.ACTION_CHUNK], rep[keys.ORIGINAL_ACTION])
    # the expert knows where to resume on Box only: another task is refused before any work
    with pytest.raises(SystemExit, match="method=dagger resumes the scripted expert"):
        _improve(pretrained, tmp_path / "table", "dagger", "task=table", "robot=stretch")
    assert not (tmp_path / "table" / "stages.json").exists()
