"""A run directory and the shared cache under bad input: corrupt files, parallel runs, moved bundles."""

import json
import shutil
import threading
import time
from dataclasses import replace
from types import SimpleNamespace

import pytest

from dgacrl.cli import main
from dgacrl.config import ImproveConfig
from dgacrl.data.experience import fingerprint_diff
from dgacrl.improve.loop import Stages, adapt_cache_key, usable_cached
from dgacrl.improve.run_files import cache_lock, read_json


def test_corrupt_json_names_the_file_and_the_fix(tmp_path):
    (tmp_path / "stages.json").write_text('{"config": {"task": "box"\x01')
    with pytest.raises(ValueError, match="stages.json is corrupt .*Restore it"):
        Stages(tmp_path, {"task": "box"})
    with pytest.raises(SystemExit, match="results.json is missing: run=.* must be a finished"):
        main(["eval", f"run={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    with pytest.raises(ValueError, match="x.json is missing: do this"):
        read_json(tmp_path / "x.json", "do this")


def test_required_setting_left_out_is_named(tmp_path):
    with pytest.raises(SystemExit, match="dgacrl eval: the setting run= is required"):
        main(["eval", f"hydra.run.dir={tmp_path}/h"])


def test_adaptation_cache_key_is_content_and_seed(tmp_path):
    """The same pretrained bytes under two paths share one adapted model; another training seed does not."""
    a = tmp_path / "a" / "models.pt"
    a.parent.mkdir()
    a.write_bytes(b"pretrained weights")
    b = tmp_path / "b.pt"
    shutil.copy(a, b)
    cfg = ImproveConfig(out="unused")
    assert adapt_cache_key(cfg, a) == adapt_cache_key(cfg, b)
    assert adapt_cache_key(cfg, a) != adapt_cache_key(replace(cfg, seed=1), a)
    b.write_bytes(b"other weights")
    assert adapt_cache_key(cfg, a) != adapt_cache_key(cfg, b)


def test_caches_and_the_store_are_keyed_by_the_simulation_version(tmp_path, monkeypatch):
    """Data recorded by an older simulation (envs.SIM_VERSION) is neither reused from the cache nor mixed into a
    resumed run's store."""
    import dgacrl.envs
    from dgacrl.improve.loop import _fingerprint, pretrain_cache_key

    a = tmp_path / "models.pt"
    a.write_bytes(b"pretrained weights")
    cfg = ImproveConfig(out="unused")
    info = {"config": SimpleNamespace(shapes=SimpleNamespace(history=15, chunk=10, token_dim=45, max_tokens=8,
                                                             n_points=32))}
    now = (pretrain_cache_key(cfg), adapt_cache_key(cfg, a), _fingerprint(cfg, info))
    monkeypatch.setattr(dgacrl.envs, "SIM_VERSION", dgacrl.envs.SIM_VERSION + 1)
    later = (pretrain_cache_key(cfg), adapt_cache_key(cfg, a), _fingerprint(cfg, info))
    assert now[0] != later[0] and now[1] != later[1]
    assert fingerprint_diff(now[2], later[2]) == [f"sim_version={now[2]['sim_version']} vs {later[2]['sim_version']}"]


def test_cache_lock_serializes_runs_that_fill_one_entry(tmp_path):
    """A second run asking for the entry another run is filling waits until that one is done."""
    root, order = tmp_path / "cache" / "adapt_x", []

    def fill(name, hold):
        with cache_lock(root):
            order.append(f"{name} in")
            time.sleep(hold)
            order.append(f"{name} out")

    first = threading.Thread(target=fill, args=("first", 0.3))
    first.start()
    time.sleep(0.05)
    fill("second", 0.0)
    first.join()
    assert order == ["first in", "first out", "second in", "second out"]


def test_unreadable_cached_bundle_is_kept_aside_and_rebuilt(tmp_path):
    bundle = tmp_path / "models.pt"
    bundle.write_bytes(b"\x80\x02truncated")
    assert not usable_cached(bundle)
    assert not bundle.exists() and (tmp_path / "models.pt.unreadable").read_bytes() == b"\x80\x02truncated"
    assert not usable_cached(tmp_path / "absent.pt")


def test_results_keep_invalid_episodes_and_execute(tmp_path):
    from dgacrl.improve.loop import build_results

    cfg = ImproveConfig(out=str(tmp_path), method="bc", execute=4)
    stages = Stages(tmp_path, {"task": "box"})
    stages.finish("bc", {"success_rate": 0.5, "successes": 1, "episodes": 2, "invalid": 1})
    stages.finish("final", {"success_rate": 0.5, "successes": 1, "episodes": 2, "invalid": 1, "ci95": [0, 1],
                            "first_eval_seed": 1_000_000})
    res = build_results(replace(cfg, eval_seed=1_000_500), stages, stages.done("final"))
    assert res["stages"]["bc"]["invalid"] == 1 and res["final"]["invalid"] == 1 and res["execute"] == 4
    assert res["final"]["first_eval_seed"] == 1_000_000  # the seeds it ran on, not the resume's
    assert json.loads((tmp_path / "stages.json").read_text())["done"]["final"]["first_eval_seed"] == 1_000_000
