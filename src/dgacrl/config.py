"""Typed configs (Hydra ConfigStore schemas) that validate values with actionable errors."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import yaml
from hydra.core.config_store import ConfigStore

from dgacrl.seeds import EVAL_SEED_BASE


def _task_embodiments(task: str) -> tuple[str, ...]:
    """The embodiments ``task`` runs on (``envs.registry.TASKS``); an unknown task raises naming the known."""
    from dgacrl.envs.registry import TASKS

    if task not in TASKS:
        raise ValueError(f"Unknown task={task!r}; choose one of {sorted(TASKS)}.")
    return TASKS[task][1]


def _check_embodiments(task: str, embodiments: list[str]) -> None:
    allowed = _task_embodiments(task)
    bad = [e for e in embodiments if e not in allowed]
    if bad or not embodiments:
        raise ValueError(f"embodiments={list(embodiments)} invalid for task={task!r}; choose from {allowed}.")


@dataclass
class DemoConfig:
    """Scripted expert on a task, per embodiment: success rate + one rollout video each."""

    task: str = "box"
    embodiments: list[str] = field(default_factory=lambda: ["franka", "hand"])
    episodes: int = 20
    noise: float = 0.0
    seed: int = 1000
    video: bool = True
    out: str = "outputs/demo"

    def validate(self) -> "DemoConfig":
        _check_embodiments(self.task, self.embodiments)
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got episodes={self.episodes}.")
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0, got noise={self.noise}.")
        return self


#: the paper's task suite (Appendix "Manipulation Task Design Details"); ``tasks=[suite]`` selects it
TASK_SUITE = ("box", "sweep", "socks", "kitchen", "microwave", "table", "basketball")


@dataclass
class ExpertSuccessConfig:
    """Expert success table over tasks × embodiments × noise levels.

    ``tasks``: task names, or ``[suite]`` for every task of ``TASK_SUITE`` that is registered;
    ``embodiments``: null = every embodiment each task runs on; a list restricts them (a task that runs
    on none of them is an error).
    """

    tasks: list[str] = field(default_factory=lambda: ["box"])
    embodiments: list[str] | None = None
    noise_levels: list[float] = field(default_factory=lambda: [0.0, 0.25, 0.5, 1.0])
    episodes: int = 50
    seed: int = 0
    out: str = "outputs/expert_success"

    def cells(self) -> list[tuple[str, str]]:
        """The (task, embodiment) pairs to run, in order."""
        from dgacrl.envs.registry import TASKS

        tasks = [t for t in TASK_SUITE if t in TASKS] if list(self.tasks) == ["suite"] else list(self.tasks)
        pairs = []
        for task in tasks:
            if task not in TASKS:
                raise ValueError(f"Unknown task={task!r} in tasks; choose from {sorted(TASKS)} or [suite].")
            allowed = TASKS[task][1]
            embs = allowed if self.embodiments is None else [e for e in self.embodiments if e in allowed]
            if not embs:
                raise ValueError(f"task={task!r} runs on {allowed}, none of embodiments={list(self.embodiments)}.")
            pairs += [(task, e) for e in embs]
        return pairs

    def validate(self) -> "ExpertSuccessConfig":
        if not self.tasks:
            raise ValueError("tasks is empty; name at least one task, e.g. tasks=[box], or tasks=[suite].")
        self.cells()
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got episodes={self.episodes}.")
        if any(n < 0 for n in self.noise_levels) or not self.noise_levels:
            raise ValueError(f"noise_levels must be a non-empty list of values >= 0, got {self.noise_levels}.")
        return self


#: ``dgacrl improve``'s ``trainer.ema_decay``: its policy stages (BC, every extraction) end with the EMA of their
#: weights, with the decay warm-up (docs/deviations.md: it removed a 9-point training-seed spread at 3,000 steps
#: and matches the last iterate at 1,000)
LOOP_EMA_DECAY = 0.999


@dataclass
class TrainerSchema:
    max_steps: int = 1500
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 1.0
    val_every: int = 500
    checkpoint_every: int = 250
    log_every: int = 25
    threads: int = 1
    #: Lightning's scale-out (docs/scaling.md): "auto" (one process) | "ddp" (the launcher re-runs the command
    #: per process; for scripts and clusters) | "ddp_spawn" (spawns from this process; notebooks, tests); on
    #: CPUs DDP uses gloo. ``devices`` processes (GPUs, or CPU processes) per node, ``num_nodes`` machines.
    #: batch_size is per process; max_steps counts optimizer steps of the whole group.
    strategy: str = "auto"
    devices: int = 1
    num_nodes: int = 1
    accelerator: str = "auto"  # "cpu" forces CPU processes even where a GPU is present
    #: Exponential moving average of the weights (Lightning's weight averaging), the weights a stage ends with;
    #: None: the last iterate (the paper names no averaging; pretraining's default). ``dgacrl improve`` sets
    #: LOOP_EMA_DECAY and averages its policy stages only. Measured (docs/results.md): 0.999 removes the
    #: training-seed noise of 3,000-step stages; without the warm-up below it lags 1,000-step ones.
    ema_decay: float | None = None
    #: ramp the average's decay up as min(ema_decay, (1 + n) / (10 + n)) after n updates (TensorFlow's
    #: ExponentialMovingAverage ``num_updates``), so a short stage's average does not keep its first iterates
    ema_warmup: bool = True
    #: learning-rate schedule (train/module.lr_factor): "constant" (the paper's) | "cosine" (decay to 0 at max_steps),
    #: each after a linear warm-up over lr_warmup_steps (0: none); the lr is then logged (lr-AdamW)
    lr_schedule: str = "constant"
    lr_warmup_steps: int = 0

    def validate(self) -> None:
        for name in ("max_steps", "batch_size", "val_every", "checkpoint_every", "log_every", "threads", "devices",
                     "num_nodes"):
            if getattr(self, name) < 1:
                raise ValueError(f"trainer.{name} must be >= 1, got {getattr(self, name)}.")
        if self.lr <= 0:
            raise ValueError(f"trainer.lr must be > 0, got {self.lr}.")
        if self.ema_decay is not None and not 0.0 < self.ema_decay < 1.0:
            raise ValueError(f"trainer.ema_decay must be in (0, 1) or null, got {self.ema_decay}.")
        from dgacrl.train.module import LR_SCHEDULES

        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"trainer.lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}.")
        if self.lr_warmup_steps < 0:
            raise ValueError(f"trainer.lr_warmup_steps must be >= 0, got {self.lr_warmup_steps}.")
        if self.strategy not in ("auto", "ddp", "ddp_spawn"):
            raise ValueError(f"trainer.strategy must be auto, ddp or ddp_spawn, got {self.strategy!r}.")
        if self.accelerator not in ("auto", "cpu", "gpu"):
            raise ValueError(f"trainer.accelerator must be auto, cpu or gpu, got {self.accelerator!r}.")


@dataclass
class PretrainMetricsSchema:
    dynamics_windows: int = 512
    policy_episodes: int = 50
    policy_task: str = "box"
    policy_embodiment: str = "hand"
    first_eval_seed: int = 100_000
    per_object_baseline_steps: int = 3000  # fit eval.dynamics_baselines.PerObjectMLP (0: no per_object_error)


@dataclass
class PretrainConfig:
    """Joint human-video pretraining of π, f, V."""

    data: str = "???"
    out: str = "???"
    seed: int = 0
    val_fraction: float = 0.1
    indicator: int = 2  # I of every human-video sample (2 = null)
    trainer: TrainerSchema = field(default_factory=TrainerSchema)
    metrics: PretrainMetricsSchema = field(default_factory=PretrainMetricsSchema)
    model: Any = None  # a preset from src/dgacrl/conf/model/ (validated by dgacrl.models.config)

    def validate(self) -> "PretrainConfig":
        import os

        if not os.path.isdir(self.data):
            raise ValueError(f"data={self.data!r} is not a directory; record one with "
                             "`dgacrl record-human out=DIR episodes=N`.")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}.")
        self.trainer.validate()
        if self.metrics.policy_episodes < 0 or self.metrics.dynamics_windows < 1:
            raise ValueError("metrics.policy_episodes must be >= 0 and metrics.dynamics_windows >= 1.")
        return self


def _check_range(name: str, value: list[float], low: float = 0.0) -> None:
    if len(value) != 2 or not low <= value[0] <= value[1]:
        raise ValueError(f"{name} must be [lo, hi] with {low} <= lo <= hi, got {name}={list(value)}.")


@dataclass
class HumanVariabilityConfig:
    """Per-episode variability of the simulated human (``experts/human_recorder.py``).

    Expert noise: with probability ``1 - tail_prob`` noise ~ U(0, ``noise_max``) (a careful human),
    else noise ~ U(``tail_noise``) (a sloppy one); failures come only from this noise and the other
    variations, never from scripted mistakes.
    """

    noise_max: float = 0.3
    tail_prob: float = 0.25
    tail_noise: list[float] = field(default_factory=lambda: [0.6, 1.5])
    speed: list[float] = field(default_factory=lambda: [0.7, 1.3])  # × every phase's max_step
    approach_yaw: float = 0.4  # rad, approach yaw offset ~ U(-a, a) (corrected during the descent)
    approach_height: list[float] = field(default_factory=lambda: [-0.03, 0.05])  # m, hover offset
    extra_hold: int = 4  # steps, each holding phase (close, release) lasts U{0..extra_hold} longer
    # Action variation the history does not predict (experts/variation.py; 0 disables an event):
    retarget_prob: float = 0.2  # per chunk of a free-space phase: its waypoint moves (rest of the phase)
    retarget_offset: float = 0.03  # m, the move ~ U(±r) in x, y and U(±r/2) in z
    retarget_every: int = 5  # steps per chunk (the policy plays H/2 = 5 actions per chunk)
    closure_timing_prob: float = 0.3  # per close/release: k steps early or late (equally likely)
    closure_shift: int = 3  # steps, k ~ U{1..closure_shift}
    near_miss_prob: float = 0.15  # per descent: first to a point off target (close, miss, re-open), retry
    near_miss_offset: list[float] = field(default_factory=lambda: [0.02, 0.04])  # m, how far off in xy
    regrasp_prob: float = 0.1  # per grasp: release and grasp again
    drop_prob: float = 0.0  # per lift after a grasp: let go in the air, grasp the fallen object again

    def validate(self) -> "HumanVariabilityConfig":
        if self.noise_max < 0:
            raise ValueError(f"variability.noise_max must be >= 0, got {self.noise_max}.")
        if not 0.0 <= self.tail_prob <= 1.0:
            raise ValueError(f"variability.tail_prob must be in [0, 1], got {self.tail_prob}.")
        _check_range("variability.tail_noise", self.tail_noise)
        _check_range("variability.speed", self.speed)
        if self.speed[0] <= 0:
            raise ValueError(f"variability.speed must be > 0, got {list(self.speed)}.")
        if len(self.approach_height) != 2 or self.approach_height[0] > self.approach_height[1]:
            raise ValueError(f"variability.approach_height must be [lo, hi], got {list(self.approach_height)}.")
        if self.approach_yaw < 0 or self.extra_hold < 0:
            raise ValueError(f"variability.approach_yaw and extra_hold must be >= 0, got "
                             f"{self.approach_yaw} and {self.extra_hold}.")
        from dgacrl.experts.variation import check_variation

        check_variation(self, "variability")
        return self


@dataclass
class RecordHumanConfig:
    """Record the simulated human-video corpus: the hand over a mixture of Box and atomic interactions."""

    out: str = ""
    episodes: int = 100
    seed: int = 0
    #: "TASK[:WEIGHT]" entries (weight 1 if omitted, normalized); instruction parameters (direction,
    #: region) are sampled uniformly. A list, so that ``mixture=[lift,push:2]`` replaces the default.
    mixture: list[str] = field(default_factory=lambda: ["box:0.3", "push:0.2", "lift:0.15", "move:0.2",
                                                        "push_box:0.15"])
    rgb: bool = False
    image_size: list[int] = field(default_factory=lambda: [96, 96])  # (h, w) of rgb and the intrinsics
    point_noise: float = 0.0  # m, simulated tracker noise
    point_dropout: float = 0.0  # per point and frame
    max_retries: int = 10  # invalid (unstable) attempts per episode index before giving up
    variability: HumanVariabilityConfig = field(default_factory=HumanVariabilityConfig)

    def validate(self) -> "RecordHumanConfig":
        from dgacrl.envs.registry import TASKS
        from dgacrl.experts import EXPERTS

        if not self.out:
            raise ValueError("out is required: dgacrl record-human out=DIR episodes=N.")
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got episodes={self.episodes}.")
        known = sorted(t for t in EXPERTS if t in TASKS and "hand" in TASKS[t][1])
        weights = self.mixture_weights()
        unknown = sorted(t for t in weights if t not in known)
        if unknown:
            raise ValueError(f"mixture has unknown task(s) {unknown}; choose from {known}.")
        if len(self.image_size) != 2 or min(self.image_size) < 8:
            raise ValueError(f"image_size must be [h, w] with h, w >= 8, got {list(self.image_size)}.")
        if self.point_noise < 0 or not 0.0 <= self.point_dropout < 1.0:
            raise ValueError(f"Need point_noise >= 0 and point_dropout in [0, 1), got {self.point_noise=} "
                             f"and {self.point_dropout=}.")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}.")
        self.variability.validate()
        return self

    def mixture_weights(self) -> dict[str, float]:
        """``mixture`` parsed into {task: weight}; raises ValueError naming a malformed entry.

        The entry ``all[:W]`` stands for every task with a hand expert (each at weight W), so
        ``mixture=[all]`` records every interaction family of the task suite (drawer, door, lid, button,
        pick/place, wipe, sweep, drop, push) with one hand."""
        from dgacrl.envs.registry import TASKS
        from dgacrl.experts import EXPERTS

        named = {str(e).partition(":")[0] for e in self.mixture}
        entries = []
        for entry in self.mixture:
            name, _, weight = str(entry).partition(":")
            if name == "all":
                entries += [f"{t}:{weight}" if weight else t for t in sorted(EXPERTS)
                            if t in TASKS and "hand" in TASKS[t][1] and t not in named]
            else:
                entries.append(entry)
        return parse_mixture(entries)


def parse_assignments(items: list[str]) -> dict[str, Any]:
    """``["key=value", ...]`` (the tools' ``--policy-set`` / ``--trainer-set`` / ``--set`` options) ->
    ``{key: value}``, each value read as YAML (``true`` / ``3`` / ``0.5`` / ``null`` / ``[a, b]``); a later
    assignment of a key wins. ``ValueError`` names an item without ``=`` or with an empty key."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = str(item).partition("=")
        if not sep or not key.strip():
            raise ValueError(f"{item!r} is not KEY=VALUE (e.g. 'ema_decay=0.999').")
        out[key.strip()] = yaml.safe_load(value)
    return out


def parse_mixture(entries: list[str]) -> dict[str, float]:
    """``["box:0.3", "lift"]`` -> ``{"box": 0.3, "lift": 1.0}`` (weights >= 0, positive sum, no repeats)."""
    weights: dict[str, float] = {}
    for entry in entries:
        name, _, weight = str(entry).partition(":")
        try:
            w = float(weight) if weight else 1.0
        except ValueError:
            raise ValueError(f"mixture entry {entry!r} must be TASK or TASK:WEIGHT (e.g. 'push:0.2').") from None
        if name in weights:
            raise ValueError(f"mixture lists {name!r} twice; give each task once.")
        if w < 0:
            raise ValueError(f"mixture weight of {name!r} must be >= 0, got {w}.")
        weights[name] = w
    if not weights or sum(weights.values()) <= 0:
        raise ValueError(f"mixture needs at least one task with a positive weight, got {list(entries)}.")
    return weights


@dataclass
class ProfileSchema:
    name: str = "quick"
    human_episodes: int = 150
    pretrain_steps: int = 500
    adapt_episodes: int = 30
    adapt_steps: int = 150
    demos: int = 25
    demo_noise: float = 0.25
    bc_steps: int = 1000
    iterations: int = 2
    rollouts_per_iter: int = 20
    finetune_steps: int = 100
    #: evaluation episodes of the intermediate iterations' policies; the BC stage and the final policy (the last
    #: iteration's) get ``eval_episodes``, on the same evaluation seeds, so the run compares them at equal size
    stage_eval_episodes: int = 10
    eval_episodes: int = 50
    repair_stride: int = 5
    batch_size: int = 32
    #: held-out states of the counterfactual probe (eval/probe.py) after each iteration's DGAC; 0: none
    probe_states: int = 0

    def validate(self) -> None:
        for name in ("human_episodes", "pretrain_steps", "demos", "bc_steps", "rollouts_per_iter",
                     "stage_eval_episodes", "eval_episodes", "repair_stride", "batch_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"profile.{name} must be >= 1, got {getattr(self, name)}.")
        for name in ("adapt_episodes", "adapt_steps", "iterations", "finetune_steps", "probe_states"):
            if getattr(self, name) < 0:
                raise ValueError(f"profile.{name} must be >= 0, got {getattr(self, name)}.")
        if self.demo_noise < 0:
            raise ValueError(f"profile.demo_noise must be >= 0, got {self.demo_noise}.")


#: ``dgac.value``: which value model DGAC uses (DGACSchema.value)
DGAC_VALUES = ("finetuned", "adapted")


def check_dgac_value(name: str) -> str:
    """``name`` if it is one of ``DGAC_VALUES``, else ``ValueError`` listing them."""
    if name not in DGAC_VALUES:
        raise ValueError(f"unknown dgac.value={name!r}; choose one of {list(DGAC_VALUES)} (finetuned: the "
                         "iteration's V, the paper's; adapted: the robot-adapted V of the BC stage).")
    return name


@dataclass
class DGACSchema:
    """DGAC's settings of ``dgacrl improve`` (``dgac.*``) and the defaults of ``dgac.DGACConfig`` (defined here
    once; docs/dgac.md). ``similarity``: "relative" (the hands' relative scene, the loop's choice, consistent
    with ``reference_frame="failed"``), "geometric" or "embedding"."""

    n_candidates: int = 16
    top_k: int = 8
    delta_v: float = 0.3
    delta_s: float = 0.3
    policy_steps: int = 5
    dynamics_steps: int = 1
    batch_size: int = 32
    similarity: str = "relative"
    sigma_s: float = 0.05
    bf16: bool = False
    #: the frame of the reference context h~_t: "failed" (translated so its hand 0 sits on the failed state's;
    #: consistent with the hand-relative similarity) | "object" (translated so the object nearest the failed hand
    #: sits on it: the reference's hand keeps its object-relative pose) | "absolute" (as recorded);
    #: DGACConfig.reference_frame
    reference_frame: str = "failed"
    #: the pose of V's wrist in a predicted state (dgac/candidates.predicted_wrist): "effector" (f's predicted
    #: effector token) | "command" (the chunk's a_{t+H-2}, with f's closure); DGACConfig.wrist_pose
    wrist_pose: str = "effector"
    #: what scores DGAC's candidates (improve/sim_scorer.py): "learned" V(f(o, a)) (the method), or the
    #: simulation-only analyses "simulator" (V of the really reached state) and "rollout" (the return after
    #: the policy continues); not in DGACConfig, the transform takes the scorer as an object
    scorer: str = "learned"
    #: scorer=rollout: at most this many states scored per iteration (a uniform subsample, the others keep
    #: their action); None: all; ignored by the other scorers
    rollout_states: int | None = None
    #: the V DGAC gates, retrieves and scores with (improve/iteration.dgac_inputs): "finetuned" (the iteration's,
    #: fine-tuned ``finetune_steps`` on its episodes, cross-fitted with value_folds > 1: the paper's) |
    #: "adapted" (the robot-adapted V of the BC stage, ``bc/models.pt``, which has seen none of the rollouts;
    #: not in the paper, docs/deviations.md). The advantage labels keep the iteration's V either way.
    value: str = "finetuned"
    #: where DGAC's N candidates come from (DGACConfig.candidate_source): "composed" (Eq. comp_fm: the policy's
    #: field composed with one retrieved reference's, w_n ~ U(0.1, 1); the paper's) | "references" (the chunks
    #: of the N successful frames most similar to the failed state, each moved into its reference_frame; not in
    #: the paper, an analysis option: docs/results.md, "the reach of DGAC's candidates")
    candidate_source: str = "composed"

    def validate(self) -> None:
        from dgacrl.dgac.frame import check_reference_frame
        from dgacrl.improve.sim_scorer import check_scorer

        from dgacrl.dgac.candidates import check_wrist_pose

        check_scorer(self.scorer)
        check_dgac_value(self.value)
        from dgacrl.dgac.transform import check_candidate_source

        check_candidate_source(self.candidate_source)
        check_reference_frame(self.reference_frame)
        check_wrist_pose(self.wrist_pose)
        for name in ("n_candidates", "top_k", "batch_size", "policy_steps", "dynamics_steps"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"dgac.{name} must be an integer >= 1, got dgac.{name}={v!r} (checked before any "
                                 "stage runs; docs/dgac.md lists the settings).")
        if self.sigma_s <= 0:
            raise ValueError(f"dgac.sigma_s must be > 0 (metres), got {self.sigma_s}.")
        if self.rollout_states is not None and (isinstance(self.rollout_states, bool) or self.rollout_states < 1):
            raise ValueError(f"dgac.rollout_states must be >= 1 or null (all states), got {self.rollout_states}.")


@dataclass
class CFGRLSchema:
    percentile: float = 70.0
    p_uncond: float = 0.1
    #: which windows get I = 1 (improve.advantage.LABELS): paper | per_step_cost | subgoal | time_to_go | outcome
    label: str = "paper"
    bin_steps: int = 10  # width of the time-to-go bins of label=time_to_go (steps)
    #: BC trains the null branch too (indicator dropout p_uncond), so CFG's unconditional branch is BC's
    bc_uncond: bool = True
    #: how the I = 0 windows train: "zero" (the paper / RECAP: the I = 0 branch, pi(a | o, I = 0)) or
    #: "unconditional" (CFGRL's two branches only: they train pi(a | o), I = 1 is the only condition; docs/improvement.md)
    negative: str = "zero"

    def validate(self) -> None:
        from dgacrl.improve.advantage import check_label

        if not 0 < self.percentile < 100:
            raise ValueError(f"cfgrl.percentile must be in (0, 100), got {self.percentile}.")
        if not 0 <= self.p_uncond < 1:
            raise ValueError(f"cfgrl.p_uncond must be in [0, 1), got {self.p_uncond}.")
        check_label(self.label)
        if self.bin_steps < 1:
            raise ValueError(f"cfgrl.bin_steps must be >= 1 step, got {self.bin_steps}.")
        if self.negative not in ("zero", "unconditional"):
            raise ValueError(f"cfgrl.negative must be 'zero' or 'unconditional', got {self.negative!r}.")


@dataclass
class AWRSchema:
    beta: float = 0.5
    max_weight: float = 20.0

    def validate(self) -> None:
        if self.beta <= 0 or self.max_weight <= 0:
            raise ValueError(f"awr.beta and awr.max_weight must be > 0, got {self.beta} and {self.max_weight}.")


@dataclass
class ImproveConfig:
    """The self-improvement pipeline (one task, robot, method, seed)."""

    task: str = "box"
    #: ``"auto"``: the task's robot (the first embodiment of ``envs.registry.TASKS[task]`` that is not the hand:
    #: the Franka for Box and Sweep, the Stretch for the other suite tasks), so one multirun over tasks needs no
    #: (task, robot) pairing; resolved when the config is built
    robot: str = "auto"
    method: str = "dgac"
    seed: int = 0
    out: str = "???"
    pretrained: Any = None
    cache: str = "outputs/cache"
    eval_seed: int = 1_000_000
    guidance: float = 1.5
    #: policy extraction each iteration starts from "pretrained" (the human-pretrained policy, the paper's
    #: "same initialization") or "previous" (the policy of the previous stage: BC, then iter k-1)
    policy_init: str = "pretrained"
    #: folds of the cross-fitted value model (improve/crossfit.py): V_k, fine-tuned without fold k's
    #: episodes, gates, scores and labels fold k; 1 = the paper's in-sample V (fine-tuned on everything)
    value_folds: int = 2
    execute: Any = None
    #: share of every extraction batch drawn from the expert demos' windows (None: the paper's uniform sampling
    #: over the extraction set, in which the loop's own rollouts dilute the demos) and from DGAC's repaired
    #: windows (None: uniform); improve/policy_update.mixture_weights, docs/deviations.md
    demo_fraction: Any = None
    repair_fraction: Any = None
    threads: int = 1
    #: rollout / evaluation worker processes (one torch thread each); None: the usable cores (dgacrl/cores.py)
    workers: Any = None
    #: redo=STAGE (bc, iter1, iter2, ..., final): run that finished stage and every later one of the run at ``out``
    #: again (their files moved to out/redone/N, their rollouts dropped from the store; improve/loop.py begin_redo)
    redo: str | None = None
    #: the run log (RUN/logs/run) also to Weights & Biases, offline (improve/run_log.py; pip install dgacrl[wandb])
    wandb: bool = False
    #: report.md shows GIFs of the BC and the final policy on the first ``gifs`` evaluation seeds (0: none)
    gifs: int = 1
    profile: ProfileSchema = field(default_factory=ProfileSchema)
    dgac: DGACSchema = field(default_factory=DGACSchema)
    cfgrl: CFGRLSchema = field(default_factory=CFGRLSchema)
    awr: AWRSchema = field(default_factory=AWRSchema)
    #: max_steps: set per stage by the profile; the policy stages (BC, extractions) end with the weights' EMA
    trainer: TrainerSchema = field(default_factory=lambda: TrainerSchema(ema_decay=LOOP_EMA_DECAY))
    model: Any = None
    #: the human-video corpus of the pretraining stage: "TASK[:WEIGHT]" entries as in ``record-human``'s
    #: ``mixture`` (``[all]``: every task with a hand expert, i.e. Box, its atomic interactions and the six
    #: suite tasks). None: ``RecordHumanConfig``'s Box-family mixture where it holds the task (task=box),
    #: else ``[all]``, so one pretrained model (cached by its mixture) serves every task and robot.
    human_mixture: list[str] | None = None
    #: the simulated human's variability in that corpus (``record-human``'s ``variability.*``: noise, speed and
    #: the action variation events of experts/variation.py); part of the pretraining cache key where it
    #: differs from the defaults
    human_variability: HumanVariabilityConfig = field(default_factory=HumanVariabilityConfig)

    def __post_init__(self) -> None:
        if self.robot == "auto":
            try:
                self.robot = next(e for e in _task_embodiments(self.task) if e != "hand")
            except ValueError:
                pass  # an unknown task: validate() names the known ones

    def human_mixture_weights(self) -> dict[str, float]:
        """The resolved ``human_mixture`` as {task: weight} (``RecordHumanConfig.mixture_weights``)."""
        return self._human_config().mixture_weights()

    def _human_config(self) -> RecordHumanConfig:
        default = RecordHumanConfig().mixture
        if self.human_mixture is not None:
            mixture = list(self.human_mixture)
        else:
            mixture = default if self.task in parse_mixture(default) else ["all"]
        return RecordHumanConfig(out=self.cache, mixture=[str(m) for m in mixture], variability=self.human_variability)

    def validate(self) -> "ImproveConfig":
        from dgacrl.envs.registry import TASKS
        from dgacrl.improve.methods import get_method

        robots = _task_embodiments(self.task)
        if self.robot not in robots:
            raise ValueError(f"task={self.task!r} does not run on robot={self.robot!r}; choose robot from "
                             f"{list(robots)} (docs/tasks.md lists each task's robot).")
        get_method(self.method)
        try:
            self.human_variability.validate()
        except ValueError as err:  # its messages name record-human's ``variability.*``
            raise ValueError(f"human_{err}") from None
        if self.pretrained is None:  # the corpus must show the task, or BC and eval have no instruction
            human = self._human_config()
            try:
                human.validate()
            except ValueError as err:
                raise ValueError(f"human_mixture: {err}") from None
            weights = human.mixture_weights()
            if weights.get(self.task, 0.0) <= 0:
                raise ValueError(
                    f"human_mixture={list(human.mixture)} records no episode of task={self.task!r}, so the "
                    f"pretrained policy would not know its instruction {TASKS[self.task][0]().instruction!r}; "
                    f"add it (human_mixture=[{self.task},...]) or use human_mixture=[all] (every hand task).")
        if not 0 <= self.seed < 9:
            raise ValueError(f"seed must be in 0..8 (training seeds are derived from it below {EVAL_SEED_BASE}), "
                             f"got seed={self.seed}.")
        if self.eval_seed < EVAL_SEED_BASE:
            raise ValueError(f"eval_seed={self.eval_seed} overlaps the training seeds; use eval_seed >= "
                             f"{EVAL_SEED_BASE}.")
        if self.guidance < 0:
            raise ValueError(f"guidance must be >= 0, got {self.guidance}.")
        for name in ("demo_fraction", "repair_fraction"):
            f = getattr(self, name)
            if f is not None and (isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 < f < 1):
                raise ValueError(f"{name} must be in (0, 1) or null (uniform sampling), got {name}={f!r}.")
        if (self.demo_fraction or 0) + (self.repair_fraction or 0) >= 1:
            raise ValueError(f"demo_fraction + repair_fraction must be < 1, got {self.demo_fraction} + "
                             f"{self.repair_fraction}.")
        if self.execute is not None:
            from dgacrl.train.factory import models_config

            chunk = models_config(self.model).shapes.chunk if self.model is not None else None
            if isinstance(self.execute, bool) or not isinstance(self.execute, int) or self.execute < 1 or \
                    (chunk is not None and self.execute > chunk):
                raise ValueError(f"execute must be null (H // 2) or an integer in 1..H"
                                 f"{f' = {chunk}' if chunk else ''} (actions played per sampled chunk), got "
                                 f"execute={self.execute!r}.")
        if self.policy_init not in ("pretrained", "previous"):
            raise ValueError(f"policy_init must be 'pretrained' or 'previous', got {self.policy_init!r}.")
        if isinstance(self.value_folds, bool) or not isinstance(self.value_folds, int) or self.value_folds < 1:
            raise ValueError(f"value_folds must be an integer >= 1 (1: the paper's in-sample V, 2: cross-fitted), "
                             f"got value_folds={self.value_folds!r}.")
        if not 0 <= self.dgac.delta_s <= 1 or self.dgac.delta_v < 0:
            raise ValueError(f"dgac.delta_s must be in [0, 1] and dgac.delta_v >= 0, got {self.dgac.delta_s} and "
                             f"{self.dgac.delta_v}.")
        from dgacrl.dgac.retrieval import make_similarity

        make_similarity(self.dgac.similarity, sigma_s=self.dgac.sigma_s)  # unknown name / bad sigma_s
        from dgacrl.cores import core_budget

        core_budget(self.workers)  # more workers than cores: says what to set
        core_budget(1, self.threads)
        self.dgac.validate()
        self.trainer.validate()
        self.profile.validate()
        self.cfgrl.validate()
        self.awr.validate()
        if isinstance(self.gifs, bool) or not isinstance(self.gifs, int) or self.gifs < 0:
            raise ValueError(f"gifs must be an integer >= 0 (0: no policy videos in report.md), got gifs={self.gifs!r}.")
        if self.wandb:
            from dgacrl.improve.run_log import require_wandb

            require_wandb()
        return self


@dataclass
class EvalConfig:
    """Evaluate the final policy of a finished improve run."""

    run: str = "???"
    episodes: int = 50
    seed: int = 2_000_000
    threads: int = 1
    workers: Any = None  # evaluation worker processes (None: the usable cores, dgacrl/cores.py)

    def validate(self) -> "EvalConfig":
        from dgacrl.cores import core_budget

        core_budget(self.workers)

        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got episodes={self.episodes}.")
        if self.seed < EVAL_SEED_BASE:
            raise ValueError(f"seed={self.seed} overlaps the training seeds (< {EVAL_SEED_BASE}); "
                             f"use seed >= {EVAL_SEED_BASE}.")
        return self


def register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(name="demo_schema", node=DemoConfig)
    cs.store(name="expert_success_schema", node=ExpertSuccessConfig)
    cs.store(name="record_human_schema", node=RecordHumanConfig)
    cs.store(name="pretrain_schema", node=PretrainConfig)
    cs.store(name="improve_schema", node=ImproveConfig)
    cs.store(name="eval_schema", node=EvalConfig)


@dataclass
class ProbeConfig:
    """``dgacrl probe``: the counterfactual probe of DGAC's selection (``eval/probe.py``, docs/dgac.md).

    Either ``run`` (a ``dgacrl improve`` run; ``iteration`` k, default its last, names the models of
    ``iterK/fv.pt``) or ``bundle`` + ``data`` (a pretrained bundle and its human corpus; ``task`` the hand task
    whose scripted human plays the states). ``states`` states, ``candidates`` chunks each, ``per_episode``
    states drawn per rollout, rollouts on seeds ``seed``.. (>= the evaluation base), split over ``workers``
    processes; ``out``: the JSON (default ``RUN/probe.json`` or next to the bundle)."""

    run: str | None = None
    iteration: int | None = None
    bundle: str | None = None
    data: str | None = None
    task: str = "box"
    states: int = 100
    candidates: int = 8
    per_episode: int = 5
    seed: int = 5_000_000
    out: str | None = None
    threads: int = 1
    workers: int = 2  # processes the episodes are split over (one torch thread each; 2 cores: 2)
    #: DGAC's reference frame (DGACConfig.reference_frame: failed | absolute); None: the run's dgac setting
    reference_frame: str | None = None
    #: also write the per-state records with V's inputs here (``eval.probe.write_dump``; tools/value_ranking.py)
    dump: str | None = None
    #: DGAC's composed candidates among the ``candidates`` (None: half; ``candidates - 1``: all but the
    #: executed chunk, the choice DGAC itself makes)
    dgac_candidates: int | None = None

    def validate(self) -> "ProbeConfig":
        import os


        for name, low in (("states", 1), ("candidates", 2), ("per_episode", 1), ("seed", EVAL_SEED_BASE),
                          ("threads", 1), ("workers", 1)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                hint = {"candidates": " (pairs of one state need two)",
                        "seed": f": held-out states come from seeds >= the evaluation base {EVAL_SEED_BASE} "
                                "(default 5000000, disjoint from training, evaluation and the ground-truth "
                                "tool's 3M/4M)"}.get(name, "")
                raise ValueError(f"{name} must be an integer >= {low}, got {name}={v!r}{hint}.")
        if self.dgac_candidates is not None and (
                isinstance(self.dgac_candidates, bool) or not isinstance(self.dgac_candidates, int)
                or not 1 <= self.dgac_candidates <= self.candidates - 1):
            raise ValueError(f"dgac_candidates must be null (half of the candidates) or an integer in "
                             f"1..candidates-1={self.candidates - 1} (the executed chunk stays), got "
                             f"dgac_candidates={self.dgac_candidates!r}.")
        if self.reference_frame is not None:
            from dgacrl.dgac.frame import check_reference_frame

            check_reference_frame(self.reference_frame)
        if (self.run is None) == (self.bundle is None):
            raise ValueError("give either run=DIR (a `dgacrl improve` run) or bundle=FILE data=DIR (a pretrained "
                             f"bundle and its human corpus), got run={self.run!r} and bundle={self.bundle!r}.")
        if self.run is not None:
            from dgacrl.eval.probe import run_iterations

            stages = os.path.join(self.run, "stages.json")
            if not os.path.isfile(stages):
                raise ValueError(f"run={self.run!r}: {stages} is missing, so it is not a `dgacrl improve` run "
                                 "directory.")
            have = run_iterations(self.run)
            if not have:
                raise ValueError(f"run={self.run!r} has no iteration with DGAC's models (iterK/fv.pt); probe a run "
                                 "of a loop method (dgac, awr, recap, v1..v5) past its first fine-tuning step.")
            if self.iteration is not None and self.iteration not in have:
                raise ValueError(f"iteration={self.iteration!r} is not in run={self.run!r}: it has iterations "
                                 f"{have} (iterK/fv.pt).")
            if self.data is not None:
                raise ValueError("data= goes with bundle=; a run's reference bank is its own experience store.")
        else:
            if not os.path.isfile(self.bundle):
                raise ValueError(f"bundle={self.bundle!r} is not a file; give a `dgacrl pretrain` models.pt.")
            if self.data is None or not os.path.isdir(self.data):
                raise ValueError(f"bundle= needs data=DIR, the human corpus (its successful episodes are DGAC's "
                                 f"reference bank); got data={self.data!r}.")
            if self.iteration is not None:
                raise ValueError("iteration= goes with run=; a bundle has no iterations.")
            from dgacrl.experts.human_recorder import task_parameters

            if "hand" not in _task_embodiments(self.task):
                raise ValueError(f"task={self.task!r} does not run on the hand, whose scripted human plays the "
                                 "states of a bundle probe.")
            if task_parameters(self.task) is not None:
                raise ValueError(f"task={self.task!r} takes an instruction parameter; probe a bundle on a task "
                                 "without one (box or a suite task).")
        return self
