"""The simulated human-video corpus: valid episodes in the on-disk format, the reward convention,
resuming without overwriting, skipped invalid episodes, the variability model, the CLI, the validator."""

import json
import os
import shutil

import numpy as np
import pytest
import torch

from dgacrl import keys
from dgacrl.envs.observation import TOKEN_DIM
from dgacrl.cli import main
from dgacrl.config import HumanVariabilityConfig, RecordHumanConfig, parse_mixture
from dgacrl.data.episode import EpisodeFormatError, list_episodes, load_episode, validate_tensordict
from dgacrl.experts import human_recorder as hr
from dgacrl.experts.waypoints import Phase

MIXTURE = ["box", "push", "lift", "move", "push_box"]


def _cfg(out, episodes=4, **kw):
    return RecordHumanConfig(out=str(out), episodes=episodes, mixture=MIXTURE, **kw)


@pytest.fixture(scope="module")
def corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("corpus")
    summary = hr.record_corpus(_cfg(out, episodes=5), progress=False)
    return out, summary


def test_recorded_episodes_are_valid_and_follow_the_reward_convention(corpus):
    out, summary = corpus
    paths = list_episodes(out)
    assert [p.name for p in paths] == [f"episode_{i:06d}" for i in range(5)]
    for p in paths:
        td, meta = load_episode(p)
        T = meta["length"]
        assert T >= 2 and td.batch_size == torch.Size([T])
        assert td[keys.TOKENS].shape == (T, 9, TOKEN_DIM) and td[keys.TRACKS].shape == (T, 68, 3)  # + effector
        assert td[keys.ACTION].shape == (T, 20) and td[keys.WRIST].shape == (T, 20)
        assert torch.equal(td[keys.ACTION][-1], td[keys.ACTION][-2])  # last frame repeats the action
        r = td[keys.REWARD]
        assert r[-1].item() in (1.0, -1.0) and torch.all(r[:-1] == 0)  # r_T on the last frame only
        assert meta["success"] == (r[-1].item() > 0)
        assert torch.allclose(td[keys.CAM_EXTRINSICS], td[keys.CAM_EXTRINSICS][0].expand(T, 4, 4))
        assert meta["embodiment"] == "hand" and meta["source"] == "sim_human"
        assert meta["task"] in MIXTURE and meta["control_dt"] == pytest.approx(0.1)
        K = np.asarray(meta["intrinsics"])
        assert K.shape == (3, 3) and K[0, 0] > 0 and K[0, 2] == meta["image_size"][1] / 2
        assert isinstance(meta["seed"], int) and meta["noise"] >= 0 and meta["index"] == int(p.name[-6:])
        noun = "box" if meta["task"] == "push_box" else "cube"
        assert noun in meta["instruction"]
    assert summary["episodes"] == 5 and summary["run"]["written"] == 5
    assert sum(row["episodes"] for row in summary["per_task"].values()) == 5
    assert json.loads((out / "corpus.json").read_text())["successes"] == summary["successes"]


def test_first_frame_is_the_reset_observation(corpus):
    out, _ = corpus
    td, meta = load_episode(out / "episode_000000")
    from dgacrl.envs import make_env

    env = make_env(meta["task"], "hand", task_kwargs=meta["task_kwargs"])
    obs, _ = env.reset(seed=meta["seed"])
    assert env.instruction == meta["instruction"]
    np.testing.assert_allclose(td[keys.TOKENS][0].numpy(), obs[keys.TOKENS], atol=1e-6)
    np.testing.assert_allclose(td[keys.TRACKS][0].numpy(), obs[keys.POINTS][:, -1], atol=1e-6)


def test_resume_continues_after_the_last_episode_and_matches_one_go(corpus, tmp_path):
    out, _ = corpus
    resumed = tmp_path / "resumed"
    shutil.copytree(out, resumed)
    before = (resumed / "episode_000004" / "data" / "action.memmap").read_bytes()
    summary = hr.record_corpus(_cfg(resumed, episodes=2), progress=False)
    assert summary["run"]["first_index"] == 5 and summary["episodes"] == 7
    assert (resumed / "episode_000004" / "data" / "action.memmap").read_bytes() == before
    one_go = tmp_path / "one_go"
    hr.record_corpus(_cfg(one_go, episodes=7), progress=False)
    for i in (5, 6):
        a, ma = load_episode(resumed / f"episode_{i:06d}")
        b, mb = load_episode(one_go / f"episode_{i:06d}")
        assert (ma["seed"], ma["task"], ma["noise"]) == (mb["seed"], mb["task"], mb["noise"])
        assert torch.equal(a[keys.ACTION], b[keys.ACTION])


def test_invalid_episodes_are_skipped_and_counted(tmp_path, monkeypatch):
    real, calls = hr.rollout, {"n": 0}

    def unstable_first(*args, **kwargs):  # the first attempt "goes unstable"
        calls["n"] += 1
        return None if calls["n"] == 1 else real(*args, **kwargs)

    monkeypatch.setattr(hr, "rollout", unstable_first)
    summary = hr.record_corpus(_cfg(tmp_path / "a", episodes=2), progress=False)
    assert summary["run"]["skipped_invalid"] == 1 and summary["episodes"] == 2
    assert load_episode(tmp_path / "a" / "episode_000000")[1]["attempt"] == 1
    monkeypatch.setattr(hr, "rollout", lambda *a, **k: None)
    summary = hr.record_corpus(_cfg(tmp_path / "b", episodes=1, max_retries=2), progress=False)
    assert summary["run"]["gave_up_indices"] == [0] and summary["run"]["skipped_invalid"] == 3
    assert summary["episodes"] == 0 and not list((tmp_path / "b").glob("episode_*"))


def test_rgb_and_tracker_imperfections(tmp_path):
    cfg = _cfg(tmp_path, episodes=1, rgb=True, image_size=[32, 40], point_dropout=0.2, point_noise=0.002)
    hr.record_corpus(cfg, progress=False)
    td, meta = load_episode(tmp_path / "episode_000000")
    assert td[keys.RGB].shape == (meta["length"], 32, 40, 3) and td[keys.RGB].dtype == torch.uint8
    assert td[keys.RGB].float().std() > 5  # a real image, not a blank
    visible = td[keys.TRACK_VISIBLE][1:]
    assert 0.1 < 1 - visible.float().mean().item() < 0.3  # ~20% dropped
    assert meta["point_dropout"] == 0.2 and meta["image_size"] == [32, 40]


def test_variability_model():
    var = HumanVariabilityConfig()
    rng = np.random.default_rng(0)
    specs = [hr.sample_spec(rng, {"box": 3.0, "lift": 1.0}, var) for _ in range(2000)]
    noise = np.array([s.noise for s in specs])
    assert abs(np.mean(noise > var.noise_max) - var.tail_prob) < 0.03
    assert noise.max() <= var.tail_noise[1] and noise.min() >= 0
    assert abs(np.mean([s.task == "box" for s in specs]) - 0.75) < 0.03
    assert all(var.speed[0] <= s.speed <= var.speed[1] for s in specs)
    push = hr.sample_spec(np.random.default_rng(1), {"push": 1.0}, var)
    assert push.task_kwargs["direction"] in ("left", "right", "forward", "back")

    phases = [Phase("approach", lambda o: (np.zeros(3), 0.5, 0.0), max_step=0.03),
              Phase("close", lambda o: (np.zeros(3), None, 1.0), hold=5),
              Phase("hold", lambda o: (np.zeros(3), None, 1.0), hold=1000)]
    spec = hr.EpisodeSpec("lift", {}, 0, 0.1, speed=0.5, approach_yaw=0.2, approach_height=0.03,
                          extra_holds=[3, 2])
    out = hr.humanize(phases, spec)
    pos, yaw, _ = out[0].waypoint({})
    assert pos[2] == pytest.approx(0.03) and yaw == pytest.approx(0.7) and out[0].max_step == pytest.approx(0.015)
    assert out[1].waypoint({})[1] is None and out[1].hold == 8 and out[2].hold == 1000


def test_mixture_and_config_errors():
    assert parse_mixture(["box:0.3", "lift"]) == {"box": 0.3, "lift": 1.0}
    with pytest.raises(ValueError, match="mixture entry 'lift:x' must be TASK or TASK:WEIGHT"):
        parse_mixture(["lift:x"])
    with pytest.raises(ValueError, match="lists 'box' twice"):
        parse_mixture(["box", "box:2"])
    with pytest.raises(ValueError, match=r"unknown task\(s\) \['fly'\]; choose from \[.*'box'.*'lift'"):
        RecordHumanConfig(out="x", mixture=["box", "fly"]).validate()
    every = RecordHumanConfig(out="x", mixture=["all", "box:3"]).mixture_weights()
    assert every["box"] == 3.0 and {"push", "lift", "move", "push_box"} <= set(every)
    assert all(w == 1.0 for t, w in every.items() if t != "box")


def test_humanize_turns_full_rotations_about_world_z():
    spec = hr.EpisodeSpec(task="box", task_kwargs={}, seed=0, noise=0.0, speed=1.0, approach_yaw=np.pi / 2,
                          approach_height=0.0)
    side = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # grasp +z along world +x
    phase = Phase("approach", lambda obs: (np.zeros(3), side, 0.0))
    (turned,) = hr.humanize([phase], spec)
    _, rot, _ = turned.waypoint({})
    np.testing.assert_allclose(rot[:, 2], [0.0, 1.0, 0.0], atol=1e-12)  # approach now along world +y
    (yawed,) = hr.humanize([Phase("approach", lambda obs: (np.zeros(3), 0.1, 0.0))], spec)
    assert yawed.waypoint({})[1] == pytest.approx(0.1 + np.pi / 2)
    with pytest.raises(ValueError, match="variability.speed must be"):
        RecordHumanConfig(out="x", variability=HumanVariabilityConfig(speed=[1.3, 0.7])).validate()


def test_cli_records_and_summarizes(tmp_path, capsys):
    main(["record-human", f"out={tmp_path}/c", "episodes=3", "mixture=[push,lift]", f"hydra.run.dir={tmp_path}/h"])
    text = capsys.readouterr().out
    assert "[record-human] wrote 3 episodes (0..2)" in text and "success rate" in text
    summary = json.loads((tmp_path / "c" / "corpus.json").read_text())
    assert summary["episodes"] == 3 and set(summary["per_task"]) <= {"push", "lift"}
    assert summary["run"]["episodes_per_s"] > 0
    with pytest.raises(SystemExit, match=r"unknown task\(s\) \['fly'\]"):
        main(["record-human", f"out={tmp_path}/d", "mixture=[fly]", f"hydra.run.dir={tmp_path}/h"])
    with pytest.raises(SystemExit, match="episodes must be >= 1"):
        main(["record-human", f"out={tmp_path}/d", "episodes=0", f"hydra.run.dir={tmp_path}/h"])
    with pytest.raises(SystemExit, match="out is required"):
        main(["record-human", f"hydra.run.dir={tmp_path}/h"])


def test_validator_rejects_truncated_and_missing_fields(corpus, tmp_path):
    out, _ = corpus
    bad = tmp_path / "episode_000000"
    shutil.copytree(out / "episode_000000", bad)
    tokens = bad / "data" / "tokens.memmap"
    size = tokens.stat().st_size
    os.truncate(tokens, size - 100)
    with pytest.raises(EpisodeFormatError, match=r"field 'tokens': data/tokens.memmap has \d+ bytes.*truncated"):
        load_episode(bad)
    assert tokens.stat().st_size == size - 100  # loading did not pad the file

    shutil.copy(out / "episode_000000" / "data" / "tokens.memmap", tokens)
    (bad / "data" / "reward.memmap").unlink()
    with pytest.raises(EpisodeFormatError, match="field 'reward' has no data file"):
        load_episode(bad)

    td, meta = load_episode(out / "episode_000001")
    with pytest.raises(EpisodeFormatError, match="missing field 'point_tracks'"):
        validate_tensordict(td.exclude(keys.TRACKS), meta)
    with pytest.raises(EpisodeFormatError, match="metadata lacks 'instruction'"):
        validate_tensordict(td, {k: v for k, v in meta.items() if k != "instruction"})


# --- action variation (experts/variation.py) ---------------------------------------------------------

from dgacrl.experts.variation import EVENTS, VariedExpert, check_variation  # noqa: E402
from dgacrl.experts.waypoints import WaypointExpert  # noqa: E402

OFF = dict(retarget_prob=0.0, closure_timing_prob=0.0, near_miss_prob=0.0, regrasp_prob=0.0, drop_prob=0.0)


def _pick_phases():
    """A pick with constant waypoints: approach → descend → close → lift → release → retreat."""
    at = np.array([0.5, 0.0, 0.03])
    return [Phase("approach", lambda o: (at + [0, 0, 0.1], 0.0, 0.0), tol=0.015, max_step=0.035),
            Phase("descend", lambda o: (at, 0.0, 0.0), tol=0.006, max_step=0.02),
            Phase("close", lambda o: (at, None, 1.0), tol=1.0, hold=5, timeout=8),
            Phase("lift", lambda o: (at + [0, 0, 0.15], None, 1.0), tol=0.02, max_step=0.03, noisy=False),
            Phase("release", lambda o: (at + [0, 0, 0.15], None, 0.0), tol=1.0, hold=4, timeout=6),
            Phase("retreat", lambda o: (at + [0.1, 0, 0.2], None, 0.0), tol=0.02, max_step=0.03, noisy=False)]


def _run_synthetic(var, seed, steps=150):
    """The varied pick on a perfect tracker (the measured wrist is the command); returns (actions, expert,
    free-space chunk starts seen)."""
    expert = VariedExpert(WaypointExpert(_pick_phases()), var, np.random.default_rng(seed), seed=seed)
    wrist = np.zeros(20)
    wrist[:3], wrist[3:9] = [0.3, 0.0, 0.3], [1, 0, 0, 0, 1, 0]
    actions, free_chunks = [], 0
    for t in range(steps):
        if expert.done:
            break
        if t % var.retarget_every == 0 and expert.phase_name in {"approach", "lift", "retreat", "reapproach"}:
            free_chunks += 1
        a = expert.act({keys.WRIST: wrist.copy()})
        actions.append(a)
        wrist = a.astype(np.float64)
    return np.array(actions), expert, free_chunks


def test_action_variation_events_happen_at_their_configured_rates():
    var = HumanVariabilityConfig(retarget_prob=0.3, closure_timing_prob=0.4, near_miss_prob=0.25, regrasp_prob=0.2,
                                 drop_prob=0.3)
    n, counts, chunks = 600, dict.fromkeys(EVENTS, 0), 0
    for seed in range(n):
        _, expert, free = _run_synthetic(var, seed)
        assert expert.done
        chunks += free
        for ev in EVENTS:
            counts[ev] += expert.counts[ev]
    assert abs(counts["near_miss"] / n - var.near_miss_prob) < 0.05  # one descent per episode
    assert abs(counts["regrasp"] / n - var.regrasp_prob) < 0.05  # one grasp per episode
    assert abs(counts["drop"] / n - var.drop_prob) < 0.05  # one lift after a grasp per episode
    timing = (counts["closure_early"] + counts["closure_late"]) / (2 * n)  # close and release (not inserted ones)
    assert abs(timing - var.closure_timing_prob) < 0.05
    assert abs(counts["closure_early"] - counts["closure_late"]) < 0.2 * (counts["closure_early"] + 1)
    assert abs(counts["retarget"] / chunks - var.retarget_prob) < 0.04  # per free-space chunk


def test_each_action_variation_event_is_disabled_by_zero():
    plain = WaypointExpert(_pick_phases(), seed=3)
    wrist = np.zeros(20)
    wrist[:3], wrist[3:9] = [0.3, 0.0, 0.3], [1, 0, 0, 0, 1, 0]
    reference = []
    while not plain.done:
        reference.append(plain.act({keys.WRIST: wrist.copy()}))
        wrist = reference[-1].astype(np.float64)
    actions, expert, _ = _run_synthetic(HumanVariabilityConfig(**OFF), seed=3)
    np.testing.assert_array_equal(actions, np.array(reference))  # all off: the scripted expert exactly
    assert all(c == 0 for c in expert.counts.values())
    prob = {"retarget": "retarget_prob", "closure_early": "closure_timing_prob",
            "closure_late": "closure_timing_prob", "near_miss": "near_miss_prob", "regrasp": "regrasp_prob",
            "drop": "drop_prob"}
    for name in sorted(set(prob.values())):
        var = HumanVariabilityConfig(**{**OFF, name: 1.0})
        total = dict.fromkeys(EVENTS, 0)
        for seed in range(20):
            for ev, c in _run_synthetic(var, seed)[1].counts.items():
                total[ev] += c
        assert {ev for ev, c in total.items() if c > 0} == {ev for ev, p in prob.items() if p == name}, name


def test_action_variation_is_recorded_and_reproducible(corpus):
    out, summary = corpus
    metas = [load_episode(p)[1] for p in list_episodes(out)]
    assert all(set(m["variation"]) == set(EVENTS) and isinstance(m["variation_seed"], int) for m in metas)
    var = summary["variation"]
    assert var["events"] == {ev: sum(m["variation"][ev] for m in metas) for ev in EVENTS}
    assert var["episodes"]["retarget"] == sum(m["variation"]["retarget"] > 0 for m in metas)
    assert var["events"]["retarget"] > 0  # on by default
    # the same spec gives the same events and actions (the episode's generator only)
    spec = hr.sample_spec(np.random.default_rng([0, 1, 0]), hr.RecordHumanConfig(out="x").mixture_weights(),
                          HumanVariabilityConfig())
    rec = hr.HumanRecorder(_cfg(out, episodes=1))
    runs = []
    for _ in range(2):
        env = rec.env(spec)
        expert = hr.make_human_expert(env, spec)
        runs.append((hr.rollout(env, expert, spec.seed).frames[keys.ACTION].numpy(), dict(expert.counts)))
    rec.close()
    np.testing.assert_array_equal(np.array(runs[0][0]), np.array(runs[1][0]))
    assert runs[0][1] == runs[1][1]


@pytest.mark.parametrize("override, message", [
    ({"retarget_prob": -0.1}, r"variability.retarget_prob must be a probability in \[0, 1\] \(0 disables"),
    ({"near_miss_prob": 1.5}, r"variability.near_miss_prob must be a probability"),
    ({"closure_timing_prob": -1}, r"variability.closure_timing_prob must be a probability"),
    ({"regrasp_prob": 2}, r"variability.regrasp_prob must be a probability"),
    ({"retarget_offset": -0.01}, r"variability.retarget_offset must be >= 0 m"),
    ({"retarget_every": 0}, r"variability.retarget_every must be >= 1 step"),
    ({"closure_shift": 0}, r"variability.closure_shift must be >= 1 step \(set closure_timing_prob=0 to disable"),
    ({"near_miss_offset": [0.04, 0.02]}, r"variability.near_miss_offset must be \[lo, hi\] m with 0 <= lo <= hi"),
])
def test_action_variation_config_errors(override, message):
    with pytest.raises(ValueError, match=message):
        RecordHumanConfig(out="x", variability=HumanVariabilityConfig(**override)).validate()
    with pytest.raises(ValueError, match=message.replace("variability", "cfg")):
        check_variation(HumanVariabilityConfig(**override), "cfg")


def test_drop_lets_the_object_fall_and_grasps_it_again(tmp_path):
    """``drop``: the hand opens in the air after the lift, the cube falls back onto the table, and the hand
    grasps and lifts it again; the episode records the event."""
    cfg = hr.RecordHumanConfig(out=str(tmp_path), episodes=1, seed=4, mixture=["lift"],
                               variability=HumanVariabilityConfig(drop_prob=1.0, near_miss_prob=0.0, regrasp_prob=0.0,
                                                                  tail_prob=0.0))
    hr.record_corpus(cfg, progress=False)
    td, meta = load_episode(tmp_path / "episode_000000")
    assert meta["variation"]["drop"] == 1
    z = td[keys.TOKENS][:, 0, 2].numpy()  # the cube's height
    rest = z[0]
    first_lift = int(np.argmax(z > rest + 0.05))
    assert first_lift > 0, "the cube is never lifted"
    fall = first_lift + int(np.argmax(z[first_lift:] < rest + 0.01))
    assert fall > first_lift, "the cube does not fall back after the lift"
    assert (z[fall:] > rest + 0.05).any(), "the cube is not lifted again after the drop"
