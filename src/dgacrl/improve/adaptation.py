"""Autonomous robot adaptation (paper, Sec. "Autonomous Robot Adaptation"; Appendix "Robot Dataset
Collection"): collect robot rollouts with the frozen human-pretrained policy, then adapt f and V on them.

Per episode index ``i`` (``rng = default_rng([seed, i, attempt])``, so a collection made in one go or
resumed in pieces is the same):

1. a scene, drawn from ``scenes`` (default ``adaptation_scenes``: the scenes the robot runs that the
   bundle's vocabulary covers — the Box scene on the Franka with the Box-family corpus; the Stretch's
   suite scenes with a suite corpus), reset with a seed drawn from ``rng``;
2. a proposal from the ``InstructionProposer`` (default ``AffordanceProposer`` restricted to the bundle's
   vocabulary): task + parameters, instruction, contact target;
3. the episode runs in the proposal's task env (same embodiment; its reset with the same seed reproduces
   the scene exactly, because every proposed interaction is feasible in it — checked), driven by the
   ``AdaptationController``: open-loop pre-contact motion, then the pretrained policy conditioned on the
   instruction until the episode ends (the interaction's success criterion — in a suite scene the
   proposal's ``InteractionCriterion`` on the scene's own env, or the task's — or its time limit);
4. the rollout is stored in the on-disk episode format (``source="adaptation"``); an episode that went
   unstable is skipped, counted, and the index retried.

``adapt_models`` then fine-tunes dynamics and value (not the policy) on the episodes with the TD term on
(×10) through the shared ``JointModule`` / ``make_trainer``. docs/adaptation.md has the procedure, what
differs from the paper, and measured numbers.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tensordict import TensorDict

from dgacrl import keys
from dgacrl.data.episode import (
    episode_from_frames,
    list_episodes,
    load_episode,
    make_meta,
    save_episode,
)
from dgacrl.experts.human_recorder import next_index, rollout
from dgacrl.experts.variation import total_counts
from dgacrl.improve.precontact import ADAPTATION_EVENTS, AdaptationController, GripperExploration, PreContactConfig
from dgacrl.improve.affordances import InstructionProposer, InteractionCriterion
from dgacrl.improve.proposer import AffordanceProposer, NoProposalError

SOURCE = "adaptation"
#: the Box scene (Box and its atomic interactions)
SCENE_TASK = "box"


@dataclass(frozen=True)
class AdaptationConfig:
    """Collection settings: the pre-contact motion, the gripper filter and the policy's sampling."""

    pre_contact: PreContactConfig = field(default_factory=PreContactConfig)
    gripper_alpha: float = 0.5  # GripperFilter: c_t = c_{t-1} + alpha (u_t - c_{t-1})
    #: the policy phase's closure flips (precontact.GripperExploration; docs/deviations.md)
    gripper_exploration: GripperExploration = field(default_factory=GripperExploration)
    execute: int | None = None  # actions played per sampled chunk (None: H // 2, PolicyActor's default)
    guidance: float = 1.0  # CFG scale of the policy (1: plain conditional sampling)
    flow_steps: int | None = None  # policy ODE steps (None: the model's config)
    max_retries: int = 10  # invalid / unproposable attempts per episode index before giving up
    image_size: tuple[int, int] = (96, 96)  # (h, w) the stored intrinsics refer to

    def __post_init__(self) -> None:
        if not 0.0 < self.gripper_alpha <= 1.0:
            raise ValueError(f"gripper_alpha must be in (0, 1], got {self.gripper_alpha}.")
        if self.max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {self.max_retries}.")


class SceneMismatchError(RuntimeError):
    """The proposal's task env reset to another layout than the proposer saw (the collector retries)."""


class CollectedEpisodes(list):
    """The collected ``(TensorDict [T], meta)`` pairs; ``stats`` counts successes, skipped invalid
    episodes, seconds and episodes per second of this collection."""

    stats: dict


def check_vocabulary(instructions: Iterable[str], vocab) -> None:
    """Raise ``ValueError`` if any instruction is missing from the bundle's ``vocab`` (the human corpus
    must cover the same atomic interactions as the robot's)."""
    missing = sorted(set(instructions) - set(vocab))
    if missing:
        raise ValueError(
            f"Adaptation episodes use instruction(s) {missing} that the bundle's vocabulary lacks (it has "
            f"{len(vocab)}: {list(vocab)}). The human-video corpus must cover the same atomic interactions: "
            "record it with a mixture that includes these tasks and pretrain again, or restrict the "
            "proposer's weights to tasks the bundle knows.")


def scene_tasks() -> list[str]:
    """Every scene of the registry: its tasks that are not Box's atomic interactions (Box and the suite)."""
    from dgacrl.envs.registry import TASKS
    from dgacrl.envs.tasks.interactions import INTERACTIONS

    return [t for t in TASKS if t not in INTERACTIONS]


def adaptation_scenes(embodiment: str, vocab=None) -> list[str]:
    """The scenes an adaptation on ``embodiment`` explores by default: every scene it runs (registry order)
    that the bundle's ``vocab`` covers — the Box scene if it holds an instruction of Box or its atomic
    interactions, a suite scene if it holds the scene task's instruction — so the proposer has something
    the pretrained policy knows to propose there (all of them without ``vocab``). With the Box-family
    corpus the Franka explores the Box scene only, as before. Raises ``ValueError`` naming what to
    configure when none is covered."""
    from dgacrl.envs.registry import TASKS
    from dgacrl.improve.affordances import interaction_instructions

    runs = [t for t in scene_tasks() if embodiment in TASKS[t][1]]

    def covered(scene: str) -> bool:
        said = interaction_instructions() if scene == SCENE_TASK else [TASKS[scene][0]().instruction]
        return vocab is None or any(s in vocab for s in said)

    known = [t for t in runs if covered(t)]
    if not known:
        raise ValueError(
            f"No adaptation scene for robot {embodiment!r}: it runs {runs}, but the bundle's vocabulary "
            f"({len(vocab)}: {list(vocab)}) holds none of their instructions, so the proposer has nothing "
            "the pretrained policy knows to propose. Pretrain on a human corpus that covers them "
            "(`dgacrl improve human_mixture=[all]`, or `dgacrl record-human mixture=[all]`), or skip the "
            "adaptation (profile.adapt_episodes=0).")
    return known


def _check_scenes(scenes: list[str], embodiment: str) -> None:
    from dgacrl.envs.registry import TASKS

    known = scene_tasks()
    bad = [s for s in scenes if s not in known or embodiment not in TASKS[s][1]]
    if bad or not scenes:
        raise ValueError(f"scenes={list(scenes)} invalid on {embodiment!r}: choose scenes it runs from "
                         f"{[t for t in known if embodiment in TASKS[t][1]]}.")


class InteractionEpisode:
    """A scene's own task env run with an atomic interaction's success criterion and time limit
    (``InteractionCriterion``) instead of the task's: reward +1 on success (terminates), −1 on the step
    that reaches ``max_steps`` (or where the task env itself ends first); ``info`` success / subgoal (1
    once done) are the interaction's. The rollout interface of ``experts.human_recorder.rollout``."""

    def __init__(self, env, criterion: InteractionCriterion):
        self.env, self.criterion, self._t = env, criterion, 0

    @property
    def unwrapped(self):
        return self.env.unwrapped

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self._t = 0
        return obs, {**info, keys.SUCCESS: np.bool_(False), keys.SUBGOAL: np.int64(0)}

    def step(self, action):
        obs, _, terminated, truncated, info = self.env.step(action)
        if info[keys.INVALID]:
            return obs, 0.0, True, False, info
        self._t += 1
        success = self.criterion.success(obs)
        truncated = not success and (self._t >= self.criterion.max_steps or terminated or truncated)
        reward = 1.0 if success else (-1.0 if truncated else 0.0)
        return obs, reward, success, truncated, {**info, keys.SUCCESS: np.bool_(success),
                                                 keys.SUBGOAL: np.int64(success)}


def _obs_config(info: dict) -> dict:
    """The env observation config matching the bundle (H', Lz, Lp)."""
    obs = {"history": info["window"].history}
    cfg = info.get("config")
    if cfg is not None:
        obs.update(max_tokens=cfg.shapes.max_tokens, n_points=cfg.shapes.n_points)
    return obs


class _Envs:
    """One cached env per (task, task_kwargs) on one embodiment and observation config."""

    def __init__(self, embodiment: str, obs: dict):
        self.embodiment, self.obs, self._envs = embodiment, obs, {}

    def get(self, task: str, task_kwargs: dict):
        from dgacrl.envs import make_env

        key = (task, tuple(sorted(task_kwargs.items())))
        if key not in self._envs:
            self._envs[key] = make_env(task, self.embodiment, task_kwargs=task_kwargs, obs=self.obs)
        return self._envs[key]

    def close(self) -> None:
        for env in self._envs.values():
            env.close()
        self._envs.clear()


def collect_episode(models, info: dict, envs: _Envs, proposer: InstructionProposer, rng: np.random.Generator,
                    cfg: AdaptationConfig = AdaptationConfig(), scenes: tuple[str, ...] = (SCENE_TASK,)
                    ) -> tuple[TensorDict, dict] | None:
    """One adaptation episode from ``rng`` (scene, proposal, policy noise), or None if it went invalid.
    Raises ``NoProposalError`` when the proposer finds nothing to do in the scene."""
    from dgacrl.eval.policy_actor import PolicyActor

    vocab, window = info["vocab"], info["window"]
    scene = scenes[0] if len(scenes) == 1 else scenes[int(rng.integers(len(scenes)))]
    scene_seed = int(rng.integers(2**31 - 1))
    scene_env = envs.get(scene, {})
    scene_obs, _ = scene_env.reset(seed=scene_seed)
    proposal = proposer.propose(scene_env, scene_obs, rng)
    check_vocabulary([proposal.instruction], vocab)
    env = envs.get(proposal.task, proposal.task_kwargs)
    criterion = getattr(proposal, "criterion", None)
    if criterion is not None:  # an atomic interaction in a suite scene: its own success and time limit
        env = InteractionEpisode(env, criterion)
    actor = PolicyActor(models["policy"], window, vocab.id(proposal.instruction), execute=cfg.execute,
                        guidance=cfg.guidance, steps=cfg.flow_steps, seed=int(rng.integers(2**31 - 1)))
    controller = AdaptationController(proposal.contact, actor, cfg.pre_contact, cfg.gripper_alpha,
                                      variation_seed=int(rng.integers(2**31 - 1)), explore=cfg.gripper_exploration)
    controller.reset()
    ep = rollout(env, controller, scene_seed)
    if ep is None:
        return None
    if not np.allclose(ep.frames[keys.TOKENS][0].numpy(), scene_obs[keys.TOKENS], atol=1e-6):
        # the task's own sampler rejected this layout (a borderline feasibility test): draw another scene
        raise SceneMismatchError(f"The {proposal.task} env did not reproduce the scene of seed {scene_seed}.")
    h, w = cfg.image_size
    K, T_cam = env.unwrapped.camera_matrices(h, w)
    td = episode_from_frames(ep.frames, T_cam)
    meta = make_meta(
        ep.steps + 1, ep.success, proposal.instruction, proposal.task, envs.embodiment,
        env.unwrapped.control_dt, K, source=SOURCE, seed=scene_seed, scene=scene,
        task_kwargs=dict(proposal.task_kwargs),
        proposal=proposal.to_meta(), subgoal=ep.subgoal,
        pre_contact_steps=controller.handover_step if controller.handover_step is not None else controller.steps,
        reached_contact=controller.handover_step is not None, contact_error=controller.contact_error,
        variation=controller.variation,
        gripper_alpha=cfg.gripper_alpha, image_size=[h, w])
    return td, meta


def collect_adaptation_episodes(models, info: dict, n_episodes: int, embodiment: str = "franka", seed: int = 0,
                                out_dir: str | os.PathLike | None = None,
                                progress: Callable[[int, dict], None] | None = None,
                                proposer: InstructionProposer | None = None,
                                cfg: AdaptationConfig = AdaptationConfig(),
                                scenes: list[str] | None = None) -> CollectedEpisodes:
    """Collect ``n_episodes`` adaptation episodes with the frozen pretrained policy ``models["policy"]``.

    ``info`` is ``load_bundle``'s (``window``, ``vocab``, ``config``). ``scenes``: the scene tasks to
    explore, one drawn per episode (default ``adaptation_scenes(embodiment, vocab)``); ``proposer``
    defaults to ``AffordanceProposer(vocabulary=vocab)``. With ``out_dir`` every episode is also saved
    (``save_episode``), numbered after the episodes already there (resumable), and
    ``out_dir/adaptation.json`` summarizes the run. ``progress(i, stats)`` is called after each episode.
    Deterministic for a ``seed``. Returns ``CollectedEpisodes`` (a list with ``.stats``). Raises
    ``ValueError`` if the first episode index finds nothing to propose in any attempt (the scenes offer
    nothing the policy's vocabulary holds), naming what to configure.
    """
    if n_episodes < 1:
        raise ValueError(f"n_episodes must be >= 1, got {n_episodes}.")
    scenes = list(adaptation_scenes(embodiment, info["vocab"]) if scenes is None else scenes)
    _check_scenes(scenes, embodiment)
    proposer = proposer or AffordanceProposer(vocabulary=info["vocab"])
    models["policy"].eval()
    first = next_index(out_dir) if out_dir is not None else 0
    if out_dir is not None:
        os.makedirs(out_dir, exist_ok=True)
    envs = _Envs(embodiment, _obs_config(info))
    out = CollectedEpisodes()
    stats = {"episodes": 0, "successes": 0, "skipped_invalid": 0, "no_proposal": 0, "scene_mismatch": 0,
             "gave_up_indices": [], "first_index": first, "frames": 0, "per_task": {}}
    start = time.perf_counter()
    try:
        for index in range(first, first + n_episodes):
            got, unproposable = None, []
            for attempt in range(cfg.max_retries + 1):
                try:
                    got = collect_episode(models, info, envs, proposer, np.random.default_rng([seed, index, attempt]),
                                          cfg, tuple(scenes))
                except NoProposalError as err:
                    stats["no_proposal"] += 1
                    unproposable.append(str(err))
                    continue
                except SceneMismatchError:
                    stats["scene_mismatch"] += 1
                    continue
                if got is not None:
                    break
                stats["skipped_invalid"] += 1
            if got is None and len(unproposable) == cfg.max_retries + 1 and not out:
                raise ValueError(
                    f"Nothing to propose on {embodiment!r} in scene(s) {scenes}: {cfg.max_retries + 1} scenes in a "
                    f"row offered no feasible interaction (last: {unproposable[-1]}). The proposer only issues "
                    f"instructions in the bundle's vocabulary ({len(info['vocab'])}: {list(info['vocab'])}); "
                    "pretrain on a human corpus that covers these scenes (improve: human_mixture=[all]), pass "
                    "other scenes or proposer weights, or skip the adaptation (profile.adapt_episodes=0).")
            if got is None:
                stats["gave_up_indices"].append(index)
                continue
            td, meta = got
            meta.update(index=index, attempt=attempt, collect_seed=seed)
            if out_dir is not None:
                save_episode(out_dir, index, td, meta)
            out.append((td, meta))
            stats["episodes"] += 1
            stats["successes"] += int(meta["success"])
            stats["frames"] += int(meta["length"])
            row = stats["per_task"].setdefault(meta["task"], {"episodes": 0, "successes": 0})
            row["episodes"] += 1
            row["successes"] += int(meta["success"])
            if progress is not None:
                progress(index, stats)
    finally:
        envs.close()
    stats["seconds"] = time.perf_counter() - start
    stats["episodes_per_s"] = stats["episodes"] / max(stats["seconds"], 1e-9)
    stats["success_rate"] = stats["successes"] / max(stats["episodes"], 1)
    stats["variation"] = total_counts([m.get("variation", {}) for _, m in out], ADAPTATION_EVENTS)
    stats["config"] = {**asdict(cfg), "embodiment": embodiment, "seed": seed, "scenes": scenes}
    out.stats = stats
    if out_dir is not None:
        with open(Path(out_dir) / "adaptation.json", "w") as f:
            json.dump(stats, f, indent=1, default=str)
    return out


def _load_episodes(episodes) -> list[tuple[TensorDict, dict]]:
    if isinstance(episodes, (str, os.PathLike)):
        episodes = list_episodes(episodes)
    return [load_episode(e) if isinstance(e, (str, os.PathLike)) else e for e in episodes]


def adapt_models(models, episodes, info: dict, steps: int, batch_size: int = 32, td_weight: float = 10.0,
                 out: str | os.PathLike = "outputs/adapt", lr: float = 1e-4, weight_decay: float = 1e-4,
                 grad_clip: float = 1.0, seed: int = 0, log_every: int = 25, checkpoint_every: int = 250,
                 resume: bool = True, save: bool = True):
    """Fine-tune dynamics f and value V (not the policy) on adaptation ``episodes``, in place.

    ``episodes``: ``(TensorDict, meta)`` pairs, episode directories, or a directory of episodes. ``info``:
    ``load_bundle``'s (``window`` and ``vocab``; with ``config`` the result is also saved as
    ``out/models.pt``). Loss: ``JointModule(LossWeights(policy=0, dynamics=1, value=1, td=td_weight))``,
    AdamW at ``lr`` (paper 1e-4), the shared ``train.fit.make_trainer`` (logs under ``out/logs``, ``last.ckpt``
    under ``out/checkpoints``; an interrupted run resumes from it when ``resume``). The normalizers stay
    those of pretraining. Returns ``(models, log_dir)``.
    """
    import lightning as L

    from dgacrl.config import TrainerSchema
    from dgacrl.data.datamodule import EpisodeDataModule
    from dgacrl.train.bundle import save_bundle
    from dgacrl.train.fit import make_trainer
    from dgacrl.train.module import JointModule, LossWeights, OptimConfig
    from dgacrl.train.pretrain import TrainThroughput

    if steps < 1:
        raise ValueError(f"steps must be >= 1, got {steps}.")
    loaded = _load_episodes(episodes)
    if not loaded:
        raise ValueError("adapt_models needs at least one episode.")
    vocab, window = info["vocab"], info["window"]
    check_vocabulary([m["instruction"] for _, m in loaded], vocab)
    L.seed_everything(seed, verbose=False)
    dm = EpisodeDataModule(window=window, batch_size=batch_size, seed=seed, train_episodes=loaded, vocab=vocab)
    policy, dynamics, value = models["policy"], models["dynamics"], models["value"]
    grad_flags = [p.requires_grad for p in policy.parameters()]
    policy.requires_grad_(False)
    policy.eval()
    dynamics.train()
    value.train()
    module = JointModule(policy, dynamics, value, LossWeights(policy=0.0, dynamics=1.0, value=1.0, td=td_weight),
                         OptimConfig(lr, weight_decay, grad_clip),
                         hparams={"stage": "adapt", "episodes": len(loaded), "window": asdict(window)})
    tcfg = TrainerSchema(max_steps=steps, batch_size=batch_size, lr=lr, weight_decay=weight_decay,
                         grad_clip=grad_clip, val_every=steps, checkpoint_every=checkpoint_every,
                         log_every=log_every)
    tcfg.validate()
    trainer = make_trainer(str(out), tcfg, [TrainThroughput()], steps, val=False)
    last = os.path.join(out, "checkpoints", "last.ckpt")
    try:
        trainer.fit(module, datamodule=dm, ckpt_path=last if resume and os.path.isfile(last) else None)
    finally:
        for p, flag in zip(policy.parameters(), grad_flags):
            p.requires_grad_(flag)
        models.eval()
    if save and info.get("config") is not None:
        save_bundle(os.path.join(out, "models.pt"), models, info["config"], window, vocab,
                    extra={**info.get("extra", {}), "stage": "adapt", "adapt_steps": int(trainer.global_step),
                           "adapt_episodes": len(loaded), "td_weight": td_weight})
    return models, trainer.log_dir
