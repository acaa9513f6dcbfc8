"""Entry points: the main job on tiny settings, config errors, the benchmark script."""

import json
import os
import subprocess
import sys

import pytest

from dgacrl.cli import main

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_demo_main_job_writes_results_and_videos(tmp_path, capsys):
    main(["demo", "episodes=2", f"out={tmp_path}", f"hydra.run.dir={tmp_path}/hydra"])
    out = capsys.readouterr().out
    assert "[demo] expert on box/franka: success" in out and "box/hand" in out
    res = json.loads((tmp_path / "demo.json").read_text())
    for emb in ("franka", "hand"):
        assert res["results"][emb]["episodes"] == 2
        assert 0 <= res["results"][emb]["success_rate"] <= 1
        assert os.path.getsize(res["results"][emb]["video"]) > 1000


def test_invalid_config_says_what_to_change(tmp_path):
    with pytest.raises(SystemExit, match="embodiments=\\['ur5'\\] invalid for task='box'"):
        main(["demo", "embodiments=[ur5]", f"out={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    with pytest.raises(SystemExit, match="unknown command 'fly'"):
        main(["fly"])


def test_expert_success_table(tmp_path, capsys):
    main(["expert-success", "embodiments=[hand]", "noise_levels=[0.0,1.0]", "episodes=2",
          f"out={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    out = capsys.readouterr().out
    assert "noise 0.0" in out and "noise 1.0" in out
    table = json.loads((tmp_path / "expert_success.json").read_text())["table"]
    assert set(table) == {"box"} and set(table["box"]) == {"hand"}
    assert set(table["box"]["hand"]) == {"0.0", "1.0"} and table["box"]["hand"]["0.0"]["episodes"] == 2


def test_expert_success_cells_and_errors():
    from dgacrl.config import TASK_SUITE, ExpertSuccessConfig

    assert ExpertSuccessConfig(tasks=["box"]).cells() == [("box", "franka"), ("box", "hand")]
    suite = ExpertSuccessConfig(tasks=["suite"], embodiments=["hand"]).cells()
    assert suite[0] == ("box", "hand") and all(e == "hand" for _, e in suite)
    assert [t for t, _ in suite] == [t for t in TASK_SUITE if t in dict(suite)]
    with pytest.raises(ValueError, match="Unknown task='nope'"):
        ExpertSuccessConfig(tasks=["nope"]).validate()
    with pytest.raises(ValueError, match="none of embodiments"):
        ExpertSuccessConfig(tasks=["box"], embodiments=["stretch_x"]).validate()


def test_bench_env_prints_ratio():
    proc = subprocess.run([sys.executable, os.path.join(ROOT, "tools", "bench_env.py"), "--episodes", "1",
                           "--pairs", "box:hand"], capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr
    line = [ln for ln in proc.stdout.splitlines() if ln.startswith("box:hand")][0]
    ratio = float(line.split()[-1])
    assert 0.05 < ratio < 1.5


def test_help_lists_the_commands(capsys):
    main(["help"])
    out = capsys.readouterr().out
    for cmd in ("demo", "record-human", "pretrain", "improve", "eval", "probe", "--help"):
        assert cmd in out, cmd


def test_messages_go_to_the_console_and_the_run_directory_log(tmp_path, capsys):
    """The package logs (``logging``, one logger per module): under Hydra the console shows each message as it is
    and RUN_DIR/COMMAND.log keeps it with time, logger and level (before: ``print``, an empty ``cli.log``)."""
    main(["demo", "episodes=1", "embodiments=[hand]", "video=false", f"out={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    out = capsys.readouterr().out
    assert "[demo] expert on box/hand: success" in out.splitlines()[-1]
    log = (tmp_path / "h" / "demo.log").read_text()
    assert "[dgacrl.eval.expert_jobs][INFO] - [demo] expert on box/hand: success" in log


def test_the_package_prints_only_command_output():
    """``print`` is left only where it is the command's output (``dgacrl help``, expert-success's table)."""
    import ast
    import pathlib

    src = pathlib.Path(ROOT) / "src" / "dgacrl"
    prints = sorted(f"{path.relative_to(src)}" for path in src.rglob("*.py")
                    for node in ast.walk(ast.parse(path.read_text()))
                    if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "print")
    assert prints == ["cli.py"] + ["eval/expert_jobs.py"] * 3, prints


def test_tool_assignments_are_read_as_yaml():
    """The tools' ``--policy-set`` / ``--trainer-set`` / ``--set`` items: YAML values, the last one wins, clear errors."""
    from dgacrl.config import parse_assignments

    got = parse_assignments(["relative_effector=true", "ema_decay=0.999", "steps=3", "x=null", "l=[1, 2]", "steps=4"])
    assert got == {"relative_effector": True, "ema_decay": 0.999, "steps": 4, "x": None, "l": [1, 2]}
    assert parse_assignments(["name=a=b"]) == {"name": "a=b"}
    for bad in ("ema_decay", "=3"):
        with pytest.raises(ValueError, match="is not KEY=VALUE"):
            parse_assignments([bad])


def test_improve_human_variability_keys_the_pretraining_and_is_validated():
    """``human_variability.*`` reaches the corpus the pipeline records, keys its pretraining cache where it
    differs from the defaults (so existing caches stay valid), and a bad value names the setting."""
    from dataclasses import replace

    from dgacrl.config import HumanVariabilityConfig, ImproveConfig
    from dgacrl.improve.loop import pretrain_cache_key

    base = ImproveConfig(out="o")
    drop = replace(base, human_variability=HumanVariabilityConfig(drop_prob=0.3))
    assert pretrain_cache_key(replace(base, human_variability=HumanVariabilityConfig())) == pretrain_cache_key(base)
    assert pretrain_cache_key(drop) != pretrain_cache_key(base)
    assert drop._human_config().variability.drop_prob == 0.3
    with pytest.raises(ValueError, match=r"human_variability\.drop_prob must be a probability"):
        replace(base, human_variability=HumanVariabilityConfig(drop_prob=1.5)).validate()


def test_bench_dgac_counts_the_work_of_a_corrected_state():
    """tools/bench_dgac.py --flops: the GFLOP per state of each phase grow with the policy's Euler steps (the
    composed field costs two policy passes per step and candidate), and the matmul rate is positive."""
    from argparse import Namespace

    import tools.bench_dgac as bench

    models, succ, fail = bench.synthetic_setup(Namespace(preset="cpu", bank=64, states=4))
    dgac = bench.transform(models, succ, n_candidates=4, batch_size=4)
    five = bench.flops_per_state(models, dgac, fail, (5, 1), 4)
    three = bench.flops_per_state(models, dgac, fail, (3, 1), 4)
    assert all(x > 0 for x in five) and five[1:] == pytest.approx(three[1:])  # dynamics and value: unchanged
    assert five[0] / three[0] == pytest.approx(5 / 3, rel=0.15)  # the policy's passes: per Euler step
    assert all(p.requires_grad for p in models.parameters())  # restored after counting
    assert bench.matmul_gflops(1, 32, seconds=0.05) > 0
