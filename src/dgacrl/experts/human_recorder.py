"""The simulated human-video corpus: the floating hand over a mixture of Box and the atomic interactions.

Stands in for HOI4D / EgoDex-style human videos (paper, Appendix "Human Video Dataset Processing"). Each
episode draws a task and its instruction parameter, then a human-like performance: an expert noise level
(mostly small, a tail of sloppy episodes — failures happen naturally, none is scripted), a speed
(× every phase's ``max_step``), an approach yaw/height offset and longer holds; and, within the episode,
action variation the history does not predict (``experts/variation.py``: re-targeting, closure timing,
near-miss grasps, re-grasps; their counts go to ``episode.json`` ``variation`` and ``corpus.json``).
Episodes are written in the on-disk episode format (``data/episode.py``, ``docs/data_format.md``) that
real videos produce.

Frame convention of a written episode of T frames (T − 1 control steps):

- ``frames[t]``: the observation at t; frame 0 is the observation after ``reset``;
- ``action[t]``: the action taken at frame t; the last frame repeats the previous action;
- ``reward[t]``: the reward received on *arriving* at frame t (the env's reward of step t − 1), so
  ``reward[0] = 0`` and ``r_T`` ∈ {+1, −1} sits on the last frame, where success/failure is observed
  (V_t = γ^{T−1−t} r_T with t the frame index).

Episode index i is drawn from ``np.random.default_rng([seed, i, attempt])``: a corpus recorded in one
go or resumed in pieces is the same corpus.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from dgacrl.config import HumanVariabilityConfig, RecordHumanConfig
from dgacrl.data.episode import EPISODE_PREFIX, META_FILE, episode_from_frames, make_meta, save_episode
from dgacrl.eval.collect import CollectedEpisode
from dgacrl.experts.variation import EVENTS, VariedExpert, total_counts
from dgacrl.experts.waypoints import Phase, WaypointExpert

logger = logging.getLogger(__name__)

SOURCE = "sim_human"
EMBODIMENT = "hand"


@dataclass(frozen=True)
class EpisodeSpec:
    """What one recorded episode performs and how (all drawn by ``sample_spec``)."""

    task: str
    task_kwargs: dict
    seed: int  # env reset seed and expert seed
    noise: float
    speed: float
    approach_yaw: float  # rad
    approach_height: float  # m
    extra_holds: list[int] = field(default_factory=list)  # per holding phase, in phase order
    variation_seed: int = 0  # generator of the action variation events (experts/variation.py)


def task_parameters(task: str) -> tuple[str, tuple[str, ...]] | None:
    """The instruction parameter of ``task`` and its choices, e.g. ``("direction", ("left", ...))``."""
    from dgacrl.envs.tasks.interactions import PARAMETERS

    return PARAMETERS.get(task)


def sample_spec(rng: np.random.Generator, mixture: dict[str, float], var: HumanVariabilityConfig) -> EpisodeSpec:
    """Draw the task (by ``mixture`` weight), its instruction parameter (uniform) and the performance."""
    names = sorted(mixture)
    weights = np.array([mixture[n] for n in names], dtype=float)
    task = names[int(rng.choice(len(names), p=weights / weights.sum()))]
    param = task_parameters(task)
    kwargs = {param[0]: str(rng.choice(param[1]))} if param else {}
    if rng.random() < var.tail_prob:
        noise = rng.uniform(*var.tail_noise)
    else:
        noise = rng.uniform(0.0, var.noise_max)
    return EpisodeSpec(
        task=task, task_kwargs=kwargs, seed=int(rng.integers(2**31 - 1)), noise=float(noise),
        speed=float(rng.uniform(*var.speed)), approach_yaw=float(rng.uniform(-var.approach_yaw, var.approach_yaw)),
        approach_height=float(rng.uniform(*var.approach_height)),
        extra_holds=[int(x) for x in rng.integers(0, var.extra_hold + 1, size=8)],
        variation_seed=int(rng.integers(2**31 - 1)))


def humanize(phases: list[Phase], spec: EpisodeSpec) -> list[Phase]:
    """The expert's phases performed like ``spec``: every ``max_step`` × speed, the ``approach``
    waypoint offset in height and yaw, each finite holding phase (0 < hold < 1000) held longer."""
    out, holds = [], iter(spec.extra_holds)

    def offset(fn):
        def waypoint(obs):
            pos, yaw, closure = fn(obs)
            pos = np.asarray(pos, dtype=np.float64) + np.array([0.0, 0.0, spec.approach_height])
            return pos, _turn_about_z(yaw, spec.approach_yaw), closure
        return waypoint

    for p in phases:
        hold = p.hold + next(holds, 0) if 0 < p.hold < 1000 else p.hold
        waypoint = offset(p.waypoint) if p.name == "approach" else p.waypoint
        out.append(replace(p, waypoint=waypoint, max_step=p.max_step * spec.speed, hold=hold))
    return out


def _turn_about_z(orient, angle: float):
    """A waypoint orientation (None, top-down yaw, or rotation [3, 3]) turned by ``angle`` about world z."""
    if orient is None:
        return None
    if np.ndim(orient) == 0:
        return float(orient) + angle
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ np.asarray(orient, dtype=np.float64)


def make_human_expert(env, spec: EpisodeSpec, var: HumanVariabilityConfig | None = None) -> VariedExpert:
    """The task's scripted expert at ``spec.noise``, performed like ``spec`` (reset with its seed), with
    the action variation events of ``var`` (default ``HumanVariabilityConfig()``) drawn from
    ``spec.variation_seed``."""
    from dgacrl.experts import make_expert

    expert = make_expert(env, noise=spec.noise, seed=spec.seed)
    expert.phases = humanize(expert.phases, spec)
    return VariedExpert(expert, var or HumanVariabilityConfig(), np.random.default_rng(spec.variation_seed),
                        seed=spec.seed)


def rollout(env, expert: WaypointExpert | VariedExpert, seed: int,
            rgb_size: tuple[int, int] | None = None) -> CollectedEpisode | None:
    """One episode of ``expert.act`` (not reset: the caller built it for the episode) from ``env.reset(seed)``,
    collected through TorchRL in this process (``collect_episodes``): its ``frames [T]`` hold the observation
    keys (``rgb [T, h, w, 3]`` with ``rgb_size``), ``action`` and ``reward`` in the frame convention of this
    module. None if it went invalid (simulator instability)."""
    from dgacrl.envs.torchrl_env import CameraFrames
    from dgacrl.eval.collect import collect_episodes
    from dgacrl.eval.policy_module import StepActorModule

    ep = collect_episodes(CameraFrames(env, rgb_size) if rgb_size else env, StepActorModule(expert.act), [seed],
                          workers=1)[0]
    return None if ep.invalid else ep


def next_index(out: str | os.PathLike) -> int:
    """The index after the last episode under ``out`` (0 for an empty or missing directory)."""
    root = Path(out)
    if not root.is_dir():
        return 0
    ids = [int(p.name[len(EPISODE_PREFIX):]) for p in root.iterdir()
           if p.is_dir() and p.name.startswith(EPISODE_PREFIX) and p.name[len(EPISODE_PREFIX):].isdigit()]
    return max(ids) + 1 if ids else 0


class HumanRecorder:
    """Records episodes of the hand into ``cfg.out`` (one cached env per task and instruction)."""

    def __init__(self, cfg: RecordHumanConfig):
        self.cfg = cfg.validate()
        self._mixture = cfg.mixture_weights()
        self._envs: dict[tuple, object] = {}

    def env(self, spec: EpisodeSpec):
        key = (spec.task, tuple(sorted(spec.task_kwargs.items())))
        if key not in self._envs:
            from dgacrl.envs import make_env

            obs = {"point_noise": self.cfg.point_noise, "point_dropout": self.cfg.point_dropout}
            self._envs[key] = make_env(spec.task, EMBODIMENT, task_kwargs=spec.task_kwargs, obs=obs)
        return self._envs[key]

    def record(self, index: int) -> tuple[Path | None, int]:
        """Record and save episode ``index``; returns (its directory or None if every attempt went
        invalid, the number of invalid attempts skipped)."""
        cfg = self.cfg
        h, w = cfg.image_size
        for attempt in range(cfg.max_retries + 1):
            spec = sample_spec(np.random.default_rng([cfg.seed, index, attempt]), self._mixture, cfg.variability)
            env = self.env(spec)
            expert = make_human_expert(env, spec, cfg.variability)
            ep = rollout(env, expert, spec.seed, rgb_size=(h, w) if cfg.rgb else None)
            if ep is None:
                continue
            K, T_cam = env.camera_matrices(h, w)
            td = episode_from_frames(ep.frames, T_cam)
            success = ep.success
            meta = make_meta(
                ep.steps + 1, success, env.instruction, spec.task, EMBODIMENT, env.control_dt, K,
                source=SOURCE, seed=spec.seed, noise=spec.noise, index=index, attempt=attempt,
                corpus_seed=cfg.seed, task_kwargs=spec.task_kwargs, speed=spec.speed,
                approach_yaw=spec.approach_yaw, approach_height=spec.approach_height,
                extra_holds=spec.extra_holds, variation_seed=spec.variation_seed, variation=dict(expert.counts),
                image_size=[h, w], point_noise=cfg.point_noise, point_dropout=cfg.point_dropout)
            return save_episode(cfg.out, index, td, meta), attempt
        return None, cfg.max_retries + 1

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def corpus_summary(out: str | os.PathLike) -> dict:
    """Counts over every episode under ``out`` (from the episode.json files): success rate, per task
    and per instruction, and the action variation events (``variation``: events in all, per event
    ``episodes`` with at least one, and the success rate of those)."""
    per_task: dict[str, dict[str, int]] = {}
    per_instruction: dict[str, dict[str, int]] = {}
    events: list[dict] = []
    n = successes = frames = 0
    for p in sorted(Path(out).glob(f"{EPISODE_PREFIX}*/{META_FILE}")):
        meta = json.loads(p.read_text())
        n += 1
        events.append({**meta.get("variation", {}), "success": bool(meta["success"])})
        successes += int(meta["success"])
        frames += int(meta["length"])
        for table, name in ((per_task, meta["task"]), (per_instruction, meta["instruction"])):
            row = table.setdefault(name, {"episodes": 0, "successes": 0})
            row["episodes"] += 1
            row["successes"] += int(meta["success"])
    return {"episodes": n, "successes": successes, "success_rate": successes / max(n, 1),
            "failure_rate": 1.0 - successes / max(n, 1) if n else 0.0, "frames": frames,
            "per_task": dict(sorted(per_task.items())), "per_instruction": dict(sorted(per_instruction.items())),
            "variation": variation_summary(events)}


def variation_summary(rows: list[dict]) -> dict:
    """``{"events": {event: count}, "episodes": {event: episodes with >= 1}, "success_rate": {event: ...
    of those episodes}, "per_episode": {event: mean count}}`` over per-episode event counts ``rows``."""
    with_event = {ev: [r for r in rows if r.get(ev, 0) > 0] for ev in EVENTS}
    return {"events": total_counts(rows), "episodes": {ev: len(v) for ev, v in with_event.items()},
            "success_rate": {ev: (sum(r["success"] for r in v) / len(v) if v else None)
                             for ev, v in with_event.items()},
            "per_episode": {ev: c / max(len(rows), 1) for ev, c in total_counts(rows).items()}}


def record_corpus(cfg: RecordHumanConfig, progress: bool = True) -> dict:
    """Record ``cfg.episodes`` new episodes into ``cfg.out`` after the existing ones (never overwriting),
    then write ``out/corpus.json``. Returns that summary; ``summary["run"]`` describes this run."""
    from tqdm import tqdm

    recorder = HumanRecorder(cfg)
    os.makedirs(cfg.out, exist_ok=True)
    first = next_index(cfg.out)
    written = successes = invalid = 0
    failed_indices: list[int] = []
    start = time.perf_counter()
    bar = tqdm(total=cfg.episodes, desc="record-human", disable=not progress, dynamic_ncols=True)
    try:
        for index in range(first, first + cfg.episodes):
            path, skipped = recorder.record(index)
            invalid += skipped
            bar.update(1)
            if path is None:
                failed_indices.append(index)
                continue
            written += 1
            successes += int(json.loads((path / META_FILE).read_text())["success"])
            bar.set_postfix(success=f"{successes}/{written}", invalid=invalid)
    finally:
        bar.close()
        recorder.close()
    seconds = time.perf_counter() - start
    summary = corpus_summary(cfg.out)
    summary["run"] = {"first_index": first, "written": written, "successes": successes,
                      "skipped_invalid": invalid, "gave_up_indices": failed_indices, "seconds": seconds,
                      "episodes_per_s": written / max(seconds, 1e-9), "config": asdict(cfg)}
    with open(Path(cfg.out) / "corpus.json", "w") as f:
        json.dump(summary, f, indent=1)
    return summary


def run_record_human(cfg: RecordHumanConfig) -> dict:
    """``dgacrl record-human``: record, then log the summary."""
    s = record_corpus(cfg)
    run = s["run"]
    logger.info(f"[record-human] wrote {run['written']} episodes ({run['first_index']}.."
                f"{run['first_index'] + run['written'] - 1}) to {cfg.out} in {run['seconds']:.1f} s "
                f"({run['episodes_per_s']:.2f} episodes/s); skipped {run['skipped_invalid']} invalid")
    logger.info(f"[record-human] this run: success {run['successes']}/{run['written']}; corpus: {s['episodes']} "
                f"episodes, success rate {s['success_rate']:.1%} (failures {s['failure_rate']:.1%})")
    for task, row in s["per_task"].items():
        logger.info(f"[record-human]   {task:<9} {row['episodes']:>5} episodes, {row['successes']:>5} successes")
    var = s["variation"]
    logger.info("[record-human] action variation (events / episodes with one): " + ", ".join(
        f"{ev} {var['events'][ev]}/{var['episodes'][ev]}" for ev in EVENTS))
    logger.info(f"[record-human] summary: {Path(cfg.out) / 'corpus.json'}")
    return s
