"""ExperienceStore: routing by outcome, persistence and resume, crash safety, fingerprints, D_repair."""

from __future__ import annotations

import json
import os

import pytest
import torch
from tensordict import TensorDict

from dgacrl import keys
from dgacrl.data import experience
from dgacrl.data.experience import (
    REPAIR_KEYS,
    ExperienceStore,
    ExperienceStoreError,
    FingerprintMismatch,
    relabeled_windows,
    store_episode_ids,
    window_index,
)
from dgacrl.data.windows import EpisodeWindows, WindowConfig
from tests.experience_helpers import synthetic_episode

torch.set_num_threads(1)

FP = {"task": "box", "robot": "franka", "chunk": 5, "history": 4}
CFG = WindowConfig(history=4, chunk=5)


def _store(root, **kw):
    kw.setdefault("capacity", 200)
    kw.setdefault("slice_len", 3)
    return ExperienceStore(root, FP, **kw)


def _fill(store):
    """success (T=6, demo), fail (T=5), success (T=7, rollout_iter1), fail (T=4, rollout_iter1)."""
    eps = [synthetic_episode(6, True, 0, "demo"), synthetic_episode(5, False, 1, "rollout_iter1"),
           synthetic_episode(7, True, 2, "rollout_iter1"), synthetic_episode(4, False, 3, "rollout_iter1")]
    return [store.add_episode(td, meta) for td, meta in eps], eps


def _repairs(store, n_repaired=2, episode=None):
    """Repair windows for the first frames of a failed episode; the first ``n_repaired`` are relabeled."""
    fail = store.records("fail")[0] if episode is None else {keys.EPISODE: episode, "length": 3}
    B = min(3, fail["length"])
    g = torch.Generator().manual_seed(7)
    return TensorDict({
        keys.EPISODE: torch.full((B,), fail[keys.EPISODE]), keys.STEP: torch.arange(B),
        keys.ACTION_CHUNK: torch.randn(B, 5, 20, generator=g), keys.ORIGINAL_ACTION: torch.randn(B, 5, 20, generator=g),
        keys.REPAIRED: torch.arange(B) < n_repaired, keys.RECOVERABLE: torch.arange(B) < n_repaired,
        keys.RETRIEVED_INDEX: torch.arange(B), keys.SIMILARITY: torch.rand(B, generator=g),
        keys.VALUE_GAP: torch.rand(B, generator=g), keys.PRED_VALUE: torch.rand(B, generator=g),
        keys.VALUE_GAIN: torch.rand(B, generator=g),
    }, batch_size=[B])


def _assert_same_episode(got, want):
    td, meta = got
    td_ref, meta_ref = want
    assert {k: v for k, v in meta.items() if k != keys.EPISODE} == meta_ref
    assert set(td.keys()) == set(td_ref.keys()) and td.batch_size == td_ref.batch_size
    for k in td_ref.keys():
        assert td[k].dtype == td_ref[k].dtype and torch.equal(td[k], td_ref[k]), k  # byte-identical


def test_routes_by_outcome_and_assigns_global_ids(tmp_path):
    with _store(tmp_path / "s") as store:
        splits, eps = _fill(store)
        assert splits == ["success", "fail", "success", "fail"]
        assert store.counts() == {"success": 2, "fail": 2, "repair": 0}
        assert store.num_frames("success") == 13 and store.num_frames("fail") == 9
        assert [r[keys.EPISODE] for r in store.records("success")] == [0, 2]
        assert [r[keys.EPISODE] for r in store.records("fail")] == [1, 3]
        succ = store.episodes("success")
        _assert_same_episode(succ[0], eps[0])
        _assert_same_episode(succ[1], eps[2])
        assert [m[keys.EPISODE] for _, m in succ] == [0, 2]
        assert [m["source"] for _, m in store.episodes("success", sources="demo")] == ["demo"]
        assert store.episodes("fail", sources=("demo",)) == []
        # frames carry the bookkeeping keys; the slice sampler returns contiguous steps of one episode
        frames = store.buffer("fail").storage[:9]
        assert frames[keys.EPISODE].tolist() == [1] * 5 + [3] * 4
        assert frames[keys.STEP].tolist() == list(range(5)) + list(range(4))
        assert not frames[keys.SUCCESS].any()
        s = store.sample_slices("success", 30).reshape(10, 3)
        assert (s[keys.EPISODE] == s[keys.EPISODE][:, :1]).all()
        assert (s[keys.STEP].diff(dim=1) == 1).all() and set(s[keys.EPISODE].unique().tolist()) <= {0, 2}
        with pytest.raises(ValueError, match="multiple of slice_len=3"):
            store.sample_slices("success", 10)


def test_episodes_feed_episode_windows(tmp_path):
    with _store(tmp_path / "s") as store:
        _fill(store)
        ds = store.windows("fail", CFG)
        assert isinstance(ds, EpisodeWindows) and len(ds) == 9
        assert store_episode_ids(ds).tolist() == [1, 3]
        g = window_index(ds, torch.tensor([3, 1]), torch.tensor([2, 0]))
        assert g.tolist() == [7, 0]
        with pytest.raises(ExperienceStoreError, match="not in the window dataset"):
            window_index(ds, torch.tensor([0]), torch.tensor([0]))
        with pytest.raises(ExperienceStoreError, match="outside episode 3"):
            window_index(ds, torch.tensor([3]), torch.tensor([4]))


def _assert_same_windows(a, b, n=None):
    idx = torch.arange(len(b)) if n is None else n
    wa, wb = a.__getitems__(idx), b.__getitems__(idx)
    assert set(wa.keys(True, True)) == set(wb.keys(True, True))
    for k in wb.keys(True, True):
        assert wa[k].dtype == wb[k].dtype and torch.equal(wa[k], wb[k]), k


def test_windows_read_in_place_equal_the_copied_episodes(tmp_path):
    """EpisodeWindows.from_store reads D_succ / D_fail in the store's memmap storage: the same windows as the
    episodes copied into memory, with no copy of the frames (the dataset's leaves are the storage's memory)."""
    with _store(tmp_path / "s") as store:
        _fill(store)
        copied = EpisodeWindows(store.episodes("success") + store.episodes("fail"), CFG)
        in_place = EpisodeWindows.from_store(store, ("success", "fail"), CFG)
        assert in_place.in_place and not copied.in_place and len(in_place) == len(copied) == 22
        assert store_episode_ids(in_place).tolist() == [0, 2, 1, 3]
        assert torch.equal(in_place.ep_start, copied.ep_start) and torch.equal(in_place.ep_success, copied.ep_success)
        _assert_same_windows(in_place, copied)
        _assert_same_windows(in_place, copied, torch.tensor([21, 0, 13, 5, 12, 14]))  # across the two splits
        for k in (keys.ACTION, keys.TRACKS, keys.TOKEN_MASK):
            assert torch.equal(in_place.field(k), copied.frames[k]), k
        assert torch.equal(in_place.frames[keys.WRIST], copied.frames[keys.WRIST])
        torch.testing.assert_close(in_place.action_stats(), copied.action_stats())
        storage = store.buffer("success").storage._storage[keys.TOKENS]
        assert in_place._parts[0][keys.TOKENS].untyped_storage().data_ptr() == storage.untyped_storage().data_ptr()
        # a filter by source, as the BC stage reads the demos
        demos = EpisodeWindows.from_store(store, ("success",), CFG, sources="demo")
        _assert_same_windows(demos, EpisodeWindows(store.episodes("success", sources="demo"), CFG))
        ds = EpisodeWindows.from_store(store, ("success", "fail"), CFG, sources="rollout_iter1")
        assert store_episode_ids(ds).tolist() == [2, 1, 3] and len(ds) == 16
        _assert_same_windows(ds, EpisodeWindows(store.episodes("success", sources="rollout_iter1")
                                                + store.episodes("fail", sources="rollout_iter1"), CFG))
        with pytest.raises(ExperienceStoreError, match="has no episodes with source"):
            EpisodeWindows.from_store(store, ("success",), CFG, sources="nothing")


def test_repair_labels_are_d_repair(tmp_path):
    """What the policy trains on from D_repair: DGAC's chunk at the repaired windows of the in-place dataset."""
    with _store(tmp_path / "s") as store:
        _fill(store)
        store.add_repairs(_repairs(store, n_repaired=2))
        ds = EpisodeWindows.from_store(store, ("success", "fail"), CFG)
        chunk, relabeled = experience.repair_labels(ds, store.repairs())
        rep = store.repairs()
        g = window_index(ds, rep[keys.EPISODE], rep[keys.STEP])
        assert relabeled.nonzero().flatten().tolist() == g[:2].tolist() == [13, 14]
        assert torch.equal(chunk[g[:2]], rep[keys.ACTION_CHUNK][:2]) and not chunk[~relabeled].any()
        # the iteration trains on D_repair, and refuses a D_repair that is not its own relabeling
        from dgacrl.improve.iteration import training_repairs

        relabels = {"index": g, "repaired": rep[keys.REPAIRED]}
        got_chunk, got_rel = training_repairs(store, ds, relabels)
        assert torch.equal(got_chunk, chunk) and torch.equal(got_rel, relabeled)
        with pytest.raises(ExperienceStoreError, match="changed behind the iteration"):
            training_repairs(store, ds, {"index": g[:1], "repaired": rep[keys.REPAIRED][:1]})
        store.clear_repairs()
        with pytest.raises(ExperienceStoreError, match="changed behind the iteration"):
            training_repairs(store, ds, relabels)
        assert training_repairs(store, ds, {"index": g[:0], "repaired": rep[keys.REPAIRED][:0]}) == (None, None)


def test_round_trip_and_resume(tmp_path):
    root = tmp_path / "s"
    store = _store(root)
    _, eps = _fill(store)
    store.add_repairs(_repairs(store))
    repairs = store.repairs()
    store.close()
    assert not (root / "scratch").exists()

    store = ExperienceStore.open(root, FP)
    assert store.counts() == {"success": 2, "fail": 2, "repair": 3}
    for got, want in zip(store.episodes("success") + store.episodes("fail"), [eps[0], eps[2], eps[1], eps[3]]):
        _assert_same_episode(got, want)
    assert (store.repairs() == repairs).all()
    # resume: the next episode continues the ids and the buffer after the restored frames
    td, meta = synthetic_episode(8, True, 9, "rollout_iter2")
    assert store.add_episode(td, meta) == "success"
    rec = store.records("success")[-1]
    assert rec[keys.EPISODE] == 4 and rec["store_start"] == 13
    _assert_same_episode(store.episodes("success", sources="rollout_iter2")[0], (td, meta))
    store.close()
    with ExperienceStore.open(root, FP) as store:
        assert store.counts() == {"success": 3, "fail": 2, "repair": 3}


def test_open_twice_and_missing_store(tmp_path):
    root = tmp_path / "s"
    store = _store(root)
    with pytest.raises(ExperienceStoreError, match="already open"):
        ExperienceStore.open(root, FP)
    with pytest.raises(ExperienceStoreError, match="already exists"):
        _store(root)
    store.close()
    with pytest.raises(ExperienceStoreError, match="closed"):
        store.counts()
    with pytest.raises(FileNotFoundError, match="missing store.json"):
        ExperienceStore.open(tmp_path / "nothing", FP)
    with ExperienceStore.open(tmp_path / "new", FP, create=True, capacity=50) as new:
        assert new.counts() == {"success": 0, "fail": 0, "repair": 0}


def test_fingerprint_mismatch(tmp_path):
    root = tmp_path / "s"
    _store(root).close()
    msg = (f"store at {root} was written by another configuration (task=box vs sweep): "
           "use a new out= directory or the same config")
    with pytest.raises(FingerprintMismatch) as err:
        ExperienceStore.open(root, {**FP, "task": "sweep"})
    assert msg in str(err.value)
    with pytest.raises(FingerprintMismatch, match=r"chunk=5 vs 30, robot=franka vs <missing>"):
        ExperienceStore.open(root, {"task": "box", "chunk": 30, "history": 4})
    ExperienceStore.open(root, dict(reversed(list(FP.items())))).close()  # order does not matter


def test_failed_save_never_corrupts_the_saved_store(tmp_path, monkeypatch):
    root = tmp_path / "s"
    store = _store(root)
    _, eps = _fill(store)
    before = (root / "store.json").read_text()

    real_replace = os.replace

    def crash_on_commit(src, dst):  # the snapshot is written, the crash hits the commit of store.json
        if os.path.basename(dst) == "store.json":
            raise OSError("simulated crash")
        real_replace(src, dst)

    monkeypatch.setattr(experience.os, "replace", crash_on_commit)
    with pytest.raises(OSError, match="simulated crash"):
        store.add_episode(*synthetic_episode(5, True, 10, "rollout_iter2"))
    monkeypatch.undo()
    assert (root / "store.json").read_text() == before
    assert sorted(p.name for p in (root / "snapshots").iterdir()) == ["fail.000005", "success.000004"]

    def crash_mid_dump(self, path):  # a half-written dump
        os.makedirs(path, exist_ok=True)
        open(os.path.join(path, "half"), "w").close()
        raise RuntimeError("killed mid-dump")

    monkeypatch.setattr(experience.TensorDictReplayBuffer, "dumps", crash_mid_dump)
    with pytest.raises(RuntimeError, match="killed mid-dump"):
        store.add_episode(*synthetic_episode(5, False, 11, "rollout_iter2"))
    monkeypatch.undo()
    assert (root / "store.json").read_text() == before
    assert not [p for p in (root / "snapshots").iterdir() if p.name.startswith(".tmp_")]
    store.close()

    with ExperienceStore.open(root, FP) as store:  # the committed state, byte for byte
        assert store.counts() == {"success": 2, "fail": 2, "repair": 0}
        _assert_same_episode(store.episodes("fail")[1], eps[3])
        # the in-memory episodes of a failed save are committed by the next successful one
        store.add_episode(*synthetic_episode(5, True, 10, "rollout_iter2"), save=False)
        store.add_episode(*synthetic_episode(5, False, 11, "rollout_iter2"), save=False)
        store.save()
    with ExperienceStore.open(root, FP) as store:
        assert store.counts() == {"success": 3, "fail": 3, "repair": 0}


def test_leftovers_of_a_killed_run_are_cleaned(tmp_path):
    root = tmp_path / "s"
    with _store(root) as store:
        _fill(store)
    snaps = root / "snapshots"
    (snaps / ".tmp_success.000099_deadbeef").mkdir()
    (snaps / ".tmp_success.000099_deadbeef" / "junk").write_text("x")
    (snaps / "fail.000042").mkdir()  # renamed but never committed
    (root / ".store.json.1234abcd.tmp").write_text("{")
    (snaps / "notes.txt").write_text("not ours")
    with ExperienceStore.open(root, FP) as store:
        assert store.counts() == {"success": 2, "fail": 2, "repair": 0}
    assert sorted(p.name for p in snaps.iterdir()) == ["fail.000005", "notes.txt", "success.000004"]
    assert not (root / ".store.json.1234abcd.tmp").exists()


def test_corrupt_or_missing_files_name_the_file(tmp_path):
    root = tmp_path / "s"
    with _store(root) as store:
        _fill(store)
    good = (root / "store.json").read_text()
    (root / "store.json").write_text(good[: len(good) // 2])
    with pytest.raises(ExperienceStoreError, match=r"store\.json: cannot read the store index"):
        ExperienceStore.open(root, FP)
    (root / "store.json").write_text(json.dumps({"format": "something"}))
    with pytest.raises(ExperienceStoreError, match=r"store\.json: not an experience-store index"):
        ExperienceStore.open(root, FP)
    (root / "store.json").write_text(good)

    tokens = root / "snapshots" / "success.000004" / "storage" / "tokens.memmap"
    data = tokens.read_bytes()
    tokens.write_bytes(data[:100])
    with pytest.raises(ExperienceStoreError, match=r"tokens\.memmap has 100 bytes.*corrupt"):
        ExperienceStore.open(root, FP)
    tokens.write_bytes(data)
    (root / "snapshots" / "fail.000005" / "storage" / "meta.json").unlink()
    with pytest.raises(ExperienceStoreError, match=r"fail\.000005/storage/meta\.json: missing"):
        ExperienceStore.open(root, FP)


def test_bad_episodes_and_capacity(tmp_path):
    with _store(tmp_path / "s", capacity={"success": 10, "fail": 200, "repair": 20}) as store:
        store.add_episode(*synthetic_episode(6, True))
        with pytest.raises(ExperienceStoreError, match="more than its capacity=10"):
            store.add_episode(*synthetic_episode(6, True, 1))
        td, meta = synthetic_episode(6, False, n_points=5)
        with pytest.raises(ExperienceStoreError, match="'point_tracks' has size 5 on axis 1"):
            store.add_episode(td, meta)
        td, meta = synthetic_episode(6, False)
        with pytest.raises(ExperienceStoreError, match="metadata lacks 'source'"):
            store.add_episode(td, {k: v for k, v in meta.items() if k != "source"})
        with pytest.raises(ExperienceStoreError, match="JSON-serializable"):
            store.add_episode(td, {**meta, "seed": object()})
        assert store.counts() == {"success": 1, "fail": 0, "repair": 0}


def test_empty_success_split_is_a_clear_error(tmp_path):
    with _store(tmp_path / "s") as store:
        store.add_episode(*synthetic_episode(5, False))
        assert store.episodes("success") == []
        with pytest.raises(ExperienceStoreError, match=r"D_success of the store at .* has no episodes.*source='demo'"):
            store.windows("success", CFG)
        with pytest.raises(ExperienceStoreError, match="is empty"):
            store.sample_slices("success", 3)


def test_repairs_add_clear_and_validation(tmp_path):
    root = tmp_path / "s"
    with _store(root) as store:
        _fill(store)
        rep = _repairs(store)
        store.add_repairs(rep[:2])
        store.add_repairs(rep[2:])
        assert store.counts()["repair"] == 3
        got = store.repairs()
        assert set(got.keys()) == set(rep.keys()) and (got == rep).all()
        with pytest.raises(ExperienceStoreError, match=r"lack \['value_gain'\]"):
            store.add_repairs(rep.exclude(keys.VALUE_GAIN))
        with pytest.raises(ExperienceStoreError, match=r"not \(episode, step_count\) frames of failed episodes"):
            store.add_repairs(_repairs(store, episode=0))  # episode 0 succeeded
        extra = rep.clone().set("note", torch.zeros(3))
        with pytest.raises(ExperienceStoreError, match=r"extra keys \['note'\] and lack \[\].*needs the same keys"):
            store.add_repairs(extra)
        store.clear_repairs()
        assert store.counts()["repair"] == 0 and store.repairs().batch_size == (0,)
        store.add_repairs(extra)  # a new iteration may carry other keys
    with ExperienceStore.open(root, FP) as store:
        assert store.counts()["repair"] == 3 and "note" in store.repairs().keys()
        store.clear_repairs()
    with ExperienceStore.open(root, FP) as store:
        assert store.counts() == {"success": 2, "fail": 2, "repair": 0}


def test_relabeled_windows(tmp_path):
    with _store(tmp_path / "s") as store:
        _fill(store)
        rep = _repairs(store, n_repaired=2)
        ds = store.windows("fail", CFG)
        td = relabeled_windows(ds, rep)
        orig = ds.__getitems__(torch.arange(3))
        torch.testing.assert_close(td[keys.ACTION_CHUNK][:2], rep[keys.ACTION_CHUNK][:2])
        torch.testing.assert_close(td[keys.ACTION_CHUNK][2], orig[keys.ACTION_CHUNK][2])
        assert td[keys.ACTION_MASK][:2].all()
        assert td[keys.REPAIRED].tolist() == [True, True, False] and td[keys.EPISODE].tolist() == [1, 1, 1]
        assert all(k in td.keys() for k in REPAIR_KEYS)


def test_reopen_with_another_capacity(tmp_path):
    root = tmp_path / "s"
    with _store(root, capacity=20) as store:
        _fill(store)  # 13 success frames
        with pytest.raises(ExperienceStoreError, match="more than its capacity=20"):
            store.add_episode(*synthetic_episode(8, True, 5))
    with pytest.raises(ExperienceStoreError, match=r"D_success holds 13 entries, more than capacity=10"):
        ExperienceStore.open(root, FP, capacity=10)
    with ExperienceStore.open(root, FP, capacity=40) as store:
        store.add_episode(*synthetic_episode(8, True, 5))
        assert store.num_frames("success") == 21
    with ExperienceStore.open(root, FP) as store:  # the grown capacity is kept
        assert store.counts() == {"success": 3, "fail": 2, "repair": 0}


def test_remove_episodes_of_later_iterations(tmp_path, monkeypatch):
    """``remove_episodes`` (what ``dgacrl improve redo=iterK`` drops): the store equals one that never held them,
    byte for byte, after a reopen; a crash while committing leaves the store as it was."""
    root, ref_root = tmp_path / "s", tmp_path / "ref"
    demo, f1 = synthetic_episode(6, True, 0, "demo"), synthetic_episode(5, False, 1, "rollout_iter1")
    later = [synthetic_episode(7, True, 2, "rollout_iter2"), synthetic_episode(4, False, 3, "rollout_iter2"),
             synthetic_episode(3, False, 4, "rollout_iter3")]
    with _store(root) as store:
        for td, meta in [demo, f1, *later]:
            store.add_episode(td, meta)
        store.add_repairs(_repairs(store))  # windows of f1 (kept)
        store.add_repairs(_repairs(store, episode=store.records("fail")[1][keys.EPISODE]))  # of iter2 (removed)
        assert store.counts()["repair"] == 6
        before = (root / "store.json").read_text()
        real_replace = os.replace

        def crash_on_commit(src, dst):
            if os.path.basename(dst) == "store.json":
                raise OSError("simulated crash")
            real_replace(src, dst)

        monkeypatch.setattr(experience.os, "replace", crash_on_commit)
        with pytest.raises(OSError, match="simulated crash"):
            store.remove_episodes({"rollout_iter2", "rollout_iter3"})
        monkeypatch.undo()
        assert (root / "store.json").read_text() == before and store.counts() == {"success": 2, "fail": 3, "repair": 6}
        assert store.remove_episodes(["rollout_iter2", "rollout_iter3"]) == 3
        assert store.remove_episodes("rollout_iter9") == 0
        assert store.counts() == {"success": 1, "fail": 1, "repair": 3}
        store.add_episode(*synthetic_episode(5, True, 5, "rollout_iter2"))  # the redone iteration's rollout
    with _store(ref_root) as ref:  # a store that never held the removed episodes
        for td, meta in [demo, f1, synthetic_episode(5, True, 5, "rollout_iter2")]:
            ref.add_episode(td, meta)
        want = {s: ref.episodes(s) for s in ("success", "fail")}
    with ExperienceStore.open(root, FP) as store:
        assert [r[keys.EPISODE] for r in store.records()] == [0, 1, 2]  # the ids a fresh store gives
        for split, eps in want.items():
            got = store.episodes(split)
            assert len(got) == len(eps)
            for g, (td, meta) in zip(got, eps):
                assert g[1] == meta
                _assert_same_episode(g, (td, {k: v for k, v in meta.items() if k != keys.EPISODE}))
        assert store.repairs()[keys.EPISODE].unique().tolist() == [1]


def test_bench_windows_tool_compares_in_place_with_copied(tmp_path, capsys):
    from tools.bench_windows import main

    with _store(tmp_path / "s") as store:
        _fill(store)
    rows = main([str(tmp_path / "s"), "--batches", "3", "--batch-size", "4", "--rounds", "1", "--history", "4",
                 "--chunk", "5"])
    assert rows["same_windows"] and rows["windows"] == 22 and rows["splits"] == ["success", "fail"]
    assert rows["in_place_over_copied"] > 0 and "same windows: True" in capsys.readouterr().out
    with pytest.raises(SystemExit, match="not an experience store"):
        main([str(tmp_path)])
