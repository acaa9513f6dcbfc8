"""The run-level log (improve/run_log.py): every training end to end on one global step, plus the stages' figures."""

from __future__ import annotations

import csv

import pytest

from dgacrl.improve.run_log import stage_order, write_run_log


def _training(d, steps, metric="train/loss"):
    path = d / "logs" / "csv" / "version_0" / "metrics.csv"
    path.parent.mkdir(parents=True)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["epoch", "step", metric])
        for s in steps:
            w.writerow([0, s, 1.0 / (s + 1)])


def _rows(log_dir):
    with (log_dir / "csv" / "metrics.csv").open(newline="") as fh:
        return [{k: v for k, v in r.items() if v != ""} for r in csv.DictReader(fh)]


def test_run_log_lays_the_trainings_end_to_end(tmp_path):
    _training(tmp_path / "bc", [9, 19])
    _training(tmp_path / "iter1" / "finetune", [4])
    _training(tmp_path / "iter1" / "crossfit" / "fold0", [1])
    _training(tmp_path / "iter1" / "policy", [9])
    done = {"demos": {"episodes": 3},
            "bc": {"successes": 2, "episodes": 4, "bundle": "bc/models.pt"},
            "iter1": {"successes": 3, "episodes": 4, "ci95": [0.3, 0.95], "rollouts": {"successes": 1, "episodes": 2},
                      "dgac": {"failed_states": 10, "recoverable": 4, "repaired": 3},
                      "labels": {"windows": 50, "positive": 10}},
            "final": {"successes": 5, "episodes": 10}}
    assert stage_order({"iter10": {}, "final": {}, "iter2": {}, "bc": {}}) == ["bc", "iter2", "iter10", "final"]
    log_dir = write_run_log(tmp_path, done)
    rows = _rows(log_dir)
    at = {(k, int(r["step"])): float(v) for r in rows for k, v in r.items() if k != "step"}
    # bc's steps 9, 19; then iter1's finetune (offset 20), its fold (offset 25), its extraction (offset 27)
    assert ("bc/bc/train/loss", 19) in at and ("iter1/finetune/train/loss", 24) in at
    assert ("iter1/crossfit/fold0/train/loss", 26) in at and ("iter1/policy/train/loss", 36) in at
    assert at[("success/bc", 20)] == 0.5 and at[("success/iter1", 37)] == 0.75 and at[("success/iter1_lo", 37)] == 0.3
    assert at[("rollouts/success", 37)] == 0.5 and at[("dgac/repaired", 37)] == 3.0
    assert at[("labels/positive_share", 37)] == pytest.approx(0.2)
    assert at[("success/final", 37)] == 0.5 and 0 < at[("success/final_lo", 37)] < 0.5  # Wilson interval
    assert list((log_dir / "tensorboard").glob("events.out.tfevents.*"))
    # rebuilt from the files: the same after a second call (a resume), nothing of the stages touched
    write_run_log(tmp_path, done)
    assert _rows(log_dir) == rows
    assert (tmp_path / "bc" / "logs" / "csv" / "version_0" / "metrics.csv").is_file()


def test_run_log_to_wandb_offline(tmp_path):
    """wandb=True: the same scalars in an offline W&B run (Lightning's WandbLogger) beside TensorBoard and CSV, one
    run under one id however often the log is rebuilt."""
    pytest.importorskip("wandb")
    _training(tmp_path / "bc", [9, 19])
    done = {"bc": {"successes": 2, "episodes": 4}, "final": {"successes": 5, "episodes": 10}}
    log_dir = write_run_log(tmp_path, done, wandb=True)
    tags = {k for r in _rows(log_dir) for k in r if k != "step"}
    assert {"bc/bc/train/loss", "success/bc", "success/final_hi"} <= tags
    (run,) = (log_dir / "wandb").glob("offline-run-*/run-*.wandb")
    wandb_id = (tmp_path / "logs" / "wandb.id").read_text()
    assert run.name == f"run-{wandb_id}.wandb"
    data = run.read_bytes()  # W&B's record log: every scalar's key is in it as text
    assert all(tag.encode() in data for tag in tags), [t for t in tags if t.encode() not in data]
    write_run_log(tmp_path, done, wandb=True)  # a rebuild (after the next stage): still one run, the same id
    assert [p.name for p in (log_dir / "wandb").glob("offline-run-*/run-*.wandb")] == [run.name]


def test_wandb_without_the_package_is_a_clear_error(tmp_path, monkeypatch):
    import sys

    from dgacrl.cli import main
    from dgacrl.config import ImproveConfig

    monkeypatch.setitem(sys.modules, "wandb", None)  # import wandb -> ImportError, as where it is not installed
    with pytest.raises(ValueError, match=r"pip install dgacrl\[wandb\]"):
        ImproveConfig(out=str(tmp_path), wandb=True).validate()
    with pytest.raises(SystemExit, match=r"dgacrl improve: wandb=true .* pip install dgacrl\[wandb\]"):
        main(["improve", "wandb=true", f"out={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    assert not (tmp_path / "stages.json").exists()
    ImproveConfig(out=str(tmp_path)).validate()  # off (the default): no wandb needed
