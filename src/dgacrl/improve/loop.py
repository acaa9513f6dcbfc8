"""``dgacrl improve``: human-video pretraining → robot adaptation → BC → iterative self-improvement.

Paper, Sec. "From Human-Video Pre-training to Robot Self-Improvement" and Fig. "pipeline":

1. pretrain π, f, V on the human-video corpus (shared across methods/seeds through ``cache``);
2. adapt f and V on autonomous robot exploration (instruction proposer → open-loop pre-contact → frozen
   human policy post-contact; TD term ×10);
3. initialize the task policy from the human-pretrained π on 25 successful expert demos (I = 1);
4. for k = 1..K: roll out π (20 episodes) → D_succ / D_fail; fine-tune f, V on all data (TD ×10); repair
   failed states with DGAC → D_repair; advantages on D_succ ∪ D_repair, I = 1[Â > ε70]; retrain π from the
   same initialization with the advantage-conditioned (CFGRL) objective — or the method's alternative;
5. evaluate every stage's policy on evaluation seeds (≥ ``EVAL_SEED_BASE``, disjoint from training).

Every stage writes its artifacts under ``out`` and is skipped when they exist, so a crashed run resumes.
"""

from __future__ import annotations

import json
import logging
import os
import re
import time
from dataclasses import asdict, fields, replace
from pathlib import Path

import torch

from dgacrl.config import ImproveConfig, ProfileSchema
from dgacrl.data.experience import SUCCESS
from dgacrl.data.windows import EpisodeWindows
from dgacrl.improve.iteration import run_iteration
from dgacrl.improve.methods import EXPERT_REPAIR, get_method
from dgacrl.improve.run_files import cache_lock, file_digest, read_json, write_json_atomic
from dgacrl.improve.run_log import write_run_log
from dgacrl.improve.policy_update import train_policy
from dgacrl.improve.rollouts import make_policy, record
from dgacrl.improve.run_setup import log, rollout_env, run_env, task_instruction
from dgacrl.seeds import ADAPT_SEEDS, DEMO_SEEDS, EVAL_SEED_BASE, ROLLOUT_SEEDS, SEED_STRIDE  # noqa: F401
from dgacrl.train.bundle import load_bundle, save_bundle


#: what to do about a corrupt stages.json (it is written atomically: only an outside hand corrupts it)
STAGES_FIX = ("it records which stages of the run are done. Restore it (e.g. from a copy of the run), or move the "
              "run directory away and start again with a new out=.")
#: the settings a resumed run must share with the stored one (``stages.json``'s ``config``)
IDENTITY = ("task", "robot", "method", "seed", "profile", "model", "dgac_scorer", "value_folds", "cfgrl_label",
            "dgac_reference_frame")
#: what a run made before an identity entry existed did: missing entries compare as these
IDENTITY_BEFORE = {"value_folds": 1, "cfgrl_label": "paper", "dgac_reference_frame": "absolute"}


def scorer_identity(cfg: ImproveConfig, method) -> str | None:
    """The DGAC scorer settings that make a run (None: the learned scorer, or a method without DGAC)."""
    d = cfg.dgac
    if method.repair is None or d.scorer == "learned":
        return None
    if d.scorer == "rollout":
        return f"dgac.scorer=rollout dgac.rollout_states={'null' if d.rollout_states is None else d.rollout_states}"
    return f"dgac.scorer={d.scorer}"


class Stages:
    """Completed stages of a run (``out/stages.json``, written atomically): name -> result dict.

    A stage's ``bundle`` is stored relative to the run directory, so a moved or copied run resumes against its
    own models; ``done`` returns it as a path under ``out``."""

    def __init__(self, out: Path, config: dict):
        self.out = Path(out)
        self.path = out / "stages.json"
        self.state = read_json(self.path, STAGES_FIX) if self.path.is_file() else {"config": config, "done": {}}
        old = self.state["config"]
        if isinstance(old.get("profile"), dict):  # profile settings added since the run was made: their defaults
            old["profile"] = {**asdict(ProfileSchema()), **old["profile"]}
        for key, before in IDENTITY_BEFORE.items():
            old.setdefault(key, before)
        diff = [k for k in IDENTITY if old.get(k) != config.get(k)]
        if diff:
            hint = ""
            if "dgac_scorer" in diff:  # None (absent in older runs) is the learned scorer
                hint = (f" It was run with {old.get('dgac_scorer') or 'dgac.scorer=learned'}, not "
                        f"{config.get('dgac_scorer') or 'dgac.scorer=learned'}: pass the former to resume it.")
            raise ValueError(f"{out} holds a run with other settings ({', '.join(f'{k}={old.get(k)!r}' for k in diff)})"
                             f"; use a new out= directory or the same configuration to resume it.{hint}")
        changed = settings_diff(old.get("settings"), config.get("settings"))
        if changed:
            raise ValueError(f"{out} was run with other settings, which resuming would silently ignore: "
                             f"{'; '.join(changed)}. Resume with the run's settings, or use a new out= directory.")

    def done(self, name: str) -> dict | None:
        d = self.state["done"].get(name)
        if d is not None and d.get("bundle") is not None:
            d = {**d, "bundle": str(run_path(self.out, d["bundle"]))}
        return d

    def add_seconds(self, seconds: dict[str, float]) -> dict[str, float]:
        """Add one invocation's wall-clock seconds per stage to the run's (a resumed run: the sum over its
        invocations, ``invocations`` their number); returns the run's totals."""
        total = self.state.setdefault("seconds", {})
        for k, v in seconds.items():
            total[k] = total.get(k, 0.0) + float(v)
        total["invocations"] = total.get("invocations", 0) + 1
        self._write()
        return dict(total)

    def _write(self) -> None:
        write_json_atomic(self.path, self.state)

    def finish(self, name: str, result: dict) -> dict:
        stored = dict(result)
        if stored.get("bundle") is not None:
            stored["bundle"] = relative_to_run(self.out, stored["bundle"])
        self.state["done"][name] = stored
        self._write()
        return result


def run_settings(cfg: ImproveConfig) -> dict:
    """Every setting besides ``IDENTITY``'s that changes a run's results (``stages.json`` → ``config.settings``):
    a resume must match them (paths, workers and threads do not change results and are left out)."""
    return json.loads(json.dumps({"dgac": asdict(cfg.dgac), "cfgrl": asdict(cfg.cfgrl), "awr": asdict(cfg.awr),
                                  "guidance": cfg.guidance, "execute": cfg.execute, "eval_seed": cfg.eval_seed,
                                  "policy_init": cfg.policy_init, "demo_fraction": cfg.demo_fraction,
                                  "repair_fraction": cfg.repair_fraction,
                                  "trainer": {k: getattr(cfg.trainer, k) for k in ("lr", "weight_decay", "grad_clip",
                                                                                   "ema_decay", "ema_warmup",
                                                                                   "lr_schedule", "lr_warmup_steps")},
                                  "human_mixture": None if cfg.human_mixture is None else list(cfg.human_mixture),
                                  "human_variability": asdict(cfg.human_variability)},
                                 default=str))


def settings_diff(old: dict | None, new: dict | None, prefix: str = "") -> list[str]:
    """``["dgac.delta_s=0.3 (the run) vs 0.2 (now)", ...]`` for the settings that differ; nothing for a run made
    before settings were recorded (``old`` None) or a setting it did not have."""
    if old is None or new is None:
        return []
    out = []
    for k in sorted(set(old) & set(new)):
        a, b = old[k], new[k]
        if isinstance(a, dict) and isinstance(b, dict):
            out += settings_diff(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}={a!r} (the run) vs {b!r} (now)")
    return out


def relative_to_run(out: Path, path) -> str:
    """``path`` as stored in a run's ``stages.json``: relative to the run directory ``out`` (absolute only for
    a file outside it)."""
    p, root = Path(path).absolute(), Path(out).absolute()
    try:
        return p.relative_to(root).as_posix()
    except ValueError:
        return str(p)


def run_path(out: Path, stored: str) -> Path:
    """A path of ``stages.json`` -> the file under the run ``out``. Runs made before paths were relative stored
    them absolute: one that names another directory's ``STAGE/FILE`` (the run was moved or copied) is taken as
    ``out/STAGE/FILE`` when that exists; anything else outside the run is refused, since resuming against
    another run's models would corrupt this one silently."""
    p = Path(stored)
    if not p.is_absolute():
        return Path(out) / p
    root = Path(out).absolute()
    if p == root or root in p.parents:
        return p
    own = root / p.parent.name / p.name
    if own.is_file():
        return own
    raise FileNotFoundError(f"{Path(out) / 'stages.json'} refers to {p}, outside this run, and the run has no "
                            f"{p.parent.name}/{p.name} of its own: it was moved or copied from another directory "
                            f"without that stage. Redo it with `dgacrl improve ... out={out} redo={p.parent.name}` (it "
                            "and every later stage run again), or use a new out=.")


# --- redo=STAGE ----------------------------------------------------------------------------------------
#: a redo in progress (``{"stages": [...], "aside": "redone/N"}``): finished by the next invocation, whatever its
#: redo=, before any stage runs, so an interrupted redo never leaves a stage half undone
REDO_FILE = "redo.json"
#: the run-level files of the final stage (and what was made from the final policy), moved aside by any redo
FINAL_FILES = ("final_policy.pt", "results.json", "report.md", "*.png", "videos", "eval_*.json", "probe.json")


def run_stages(cfg: ImproveConfig, method) -> list[str]:
    """The stages ``redo=`` can name, in the order the run makes them: bc, iter1..iterK (loop methods), final."""
    iters = [f"iter{k}" for k in range(1, cfg.profile.iterations + 1)] if method.loop else []
    return ["bc", *iters, "final"]


def redo_targets(cfg: ImproveConfig, method) -> list[str]:
    """``redo=STAGE`` -> STAGE and every later stage (``[]`` without redo=); an unknown stage raises ``ValueError``
    listing the stages (checked before any work)."""
    if cfg.redo is None:
        return []
    names = run_stages(cfg, method)
    if str(cfg.redo) not in names:
        raise ValueError(f"redo={cfg.redo!r} is not a stage of this run ({cfg.method}, {cfg.profile.iterations} "
                         f"iterations); choose one of {', '.join(names)} (it and every later stage run again).")
    return names[names.index(str(cfg.redo)):]


def begin_redo(cfg: ImproveConfig, method, out: Path, stages: Stages) -> dict | None:
    """Start ``redo=`` (and finish an interrupted one): record it in ``out/redo.json``, take the stages out of
    ``stages.json`` and move their directories and the final files to ``out/redone/N``. Every step is repeatable;
    ``finish_redo`` drops the stages' rollouts from the store once it is open and removes the record."""
    targets = redo_targets(cfg, method)
    marker = out / REDO_FILE
    pending = read_json(marker, f"it records a redo in progress; delete it and run again with redo={cfg.redo or 'STAGE'}"
                        ) if marker.is_file() else None
    if targets and pending is None:
        started = [t for t in targets if t in stages.state["done"] or (t != "final" and (out / t).exists())]
        if not started:
            done = ", ".join(stages.state["done"]) or "none"
            raise ValueError(f"redo={cfg.redo}: {out} has nothing of {cfg.redo} or a later stage to redo (done: "
                             f"{done}); run without redo= to go on with the run.")
    if not targets and pending is None:
        return None
    names = run_stages(cfg, method)
    if pending is not None:
        log(f"finishing the interrupted redo of {', '.join(pending['stages'])} ({marker})")
        first = min(names.index(t) for t in [*pending["stages"], *targets[:1]])
        redo = {"stages": names[first:], "aside": pending["aside"]}
    else:
        taken = [int(p.name) for p in (out / "redone").glob("*") if p.name.isdigit()]
        redo = {"stages": targets, "aside": f"redone/{max(taken, default=0) + 1}"}
    write_json_atomic(marker, redo)
    for t in redo["stages"]:
        stages.state["done"].pop(t, None)
    stages._write()
    aside = out / redo["aside"]
    moved = [out / t for t in redo["stages"] if t != "final" and (out / t).exists()]
    moved += [p for pattern in FINAL_FILES for p in sorted(out.glob(pattern))]
    for p in moved:
        aside.mkdir(parents=True, exist_ok=True)
        p.rename(aside / p.name)  # one rename each: a file is either still in the run or aside
    log(f"redo: {', '.join(redo['stages'])} run again; their files are kept in {aside}")
    return redo


def finish_redo(out: Path, redo: dict | None, store, done: dict, wandb: bool = False) -> None:
    """The second half of ``begin_redo``, with the store open: drop the redone iterations' rollouts
    (``rollout_iterK`` and later), rebuild the run log, remove ``out/redo.json``."""
    if redo is None:
        return
    iters = {f"rollout_{t}" for t in redo["stages"] if re.fullmatch(r"iter\d+", t)}
    dropped = store.remove_episodes(iters) if iters else 0
    if dropped:
        log(f"redo: dropped {dropped} rollout episodes ({', '.join(sorted(iters))}) from the store: {store.counts()}")
    write_run_log(out, done, wandb)
    (out / REDO_FILE).unlink(missing_ok=True)


def read_run(run: str | os.PathLike) -> tuple[ImproveConfig, dict]:
    """A ``dgacrl improve`` run directory's ``(cfg, done)`` from its ``stages.json``: ``cfg`` carries the run's
    task, robot, method, seed, profile and the settings it recorded (``run_settings``: dgac, cfgrl, awr,
    guidance, execute, ...; a run made before they were recorded gets ``ImproveConfig``'s defaults for them),
    ``out`` = ``run``; ``done`` the finished stages' results. For analysis tools."""
    path = Path(run) / "stages.json"
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: {run} is not a `dgacrl improve` run directory.")
    state = read_json(path, STAGES_FIX)
    c = state["config"]
    cfg = ImproveConfig(task=c["task"], robot=c["robot"], method=c["method"], seed=c["seed"], out=str(run))
    return recorded_settings(cfg, c), state["done"]


def recorded_settings(cfg: ImproveConfig, config: dict) -> ImproveConfig:
    """``cfg`` with the profile, model and ``run_settings`` that a run's ``stages.json`` ``config`` recorded
    (fields it does not know, e.g. of a later version, are left at ``cfg``'s)."""
    def merged(obj, saved: dict | None):
        if not saved:
            return obj
        known = {f.name for f in fields(obj)}
        return replace(obj, **{k: v for k, v in saved.items() if k in known})

    s = config.get("settings") or {}
    cfg = replace(cfg, profile=merged(cfg.profile, config.get("profile")), dgac=merged(cfg.dgac, s.get("dgac")),
                  cfgrl=merged(cfg.cfgrl, s.get("cfgrl")), awr=merged(cfg.awr, s.get("awr")),
                  trainer=merged(cfg.trainer, s.get("trainer")),
                  human_variability=merged(cfg.human_variability, s.get("human_variability")))
    for name in ("guidance", "execute", "eval_seed", "policy_init", "demo_fraction", "repair_fraction",
                 "human_mixture"):
        if name in s:
            setattr(cfg, name, s[name])
    if config.get("model") is not None:
        cfg.model = config["model"]
    if "value_folds" in config:
        cfg.value_folds = config["value_folds"]
    return cfg


def start_bundle(run: str | os.PathLike, k: int) -> Path:
    """The bundle iteration ``k`` of ``run`` started from (the stage before it: ``bc/models.pt`` for k = 1, else
    ``iter{k-1}/models.pt``): the policy that collected its rollouts. For analysis tools."""
    return Path(run) / ("bc" if k == 1 else f"iter{k - 1}") / "models.pt"


def open_store(cfg: ImproveConfig, info: dict):
    """The experience store of the run at ``cfg.out`` (``ExperienceStore.open`` with the run's fingerprint;
    refused while the run itself holds it)."""
    from dgacrl.data.experience import ExperienceStore

    return ExperienceStore.open(Path(cfg.out) / "store", _fingerprint(cfg, info))


def _fingerprint(cfg: ImproveConfig, info: dict) -> dict:
    from dgacrl.envs import SIM_VERSION

    mc = info["config"]
    return {"task": cfg.task, "robot": cfg.robot, "history": mc.shapes.history, "chunk": mc.shapes.chunk,
            "token_dim": mc.shapes.token_dim, "max_tokens": mc.shapes.max_tokens, "n_points": mc.shapes.n_points,
            "sim_version": SIM_VERSION}


def _cache_key(*parts) -> str:
    import hashlib

    return hashlib.sha1(json.dumps(parts, sort_keys=True, default=str).encode()).hexdigest()[:12]


# --- stage 1: human videos + pretraining ------------------------------------------------------------
def stage_pretrain(cfg: ImproveConfig) -> Path:
    """The human-pretrained bundle: ``cfg.pretrained``, or recorded + pretrained into the cache."""
    if cfg.pretrained:
        return check_task_instruction(cfg, Path(cfg.pretrained))
    root = Path(cfg.cache) / f"pretrain_{pretrain_cache_key(cfg)}"
    with cache_lock(root):  # a run beside this one that needs the same model waits for it
        return check_task_instruction(cfg, _fill_pretrain_cache(cfg, root))


def _fill_pretrain_cache(cfg: ImproveConfig, root: Path) -> Path:
    from dgacrl.config import PretrainConfig, PretrainMetricsSchema, RecordHumanConfig, TrainerSchema
    from dgacrl.experts.human_recorder import next_index, record_corpus
    from dgacrl.train.pretrain import run_pretrain

    p, mixture = cfg.profile, cfg.human_mixture_weights()
    bundle = root / "models.pt"
    if usable_cached(bundle):
        log(f"human-pretrained models from the cache: {bundle}")
        return bundle
    missing = p.human_episodes - next_index(root / "human")  # resumable: record only what is missing
    if missing > 0:
        log(f"recording {missing} human-video episodes (floating hand, mixture {mixture}) -> {root / 'human'}")
        record_corpus(RecordHumanConfig(out=str(root / "human"), episodes=missing, seed=0,
                                        mixture=[f"{t}:{w}" for t, w in mixture.items()],
                                        variability=cfg.human_variability))
    log(f"pretraining pi, f, V for {p.pretrain_steps} steps")
    run_pretrain(PretrainConfig(
        data=str(root / "human"), out=str(root), seed=0, val_fraction=0.1, model=cfg.model,
        trainer=TrainerSchema(max_steps=p.pretrain_steps, batch_size=p.batch_size, threads=cfg.threads,
                              val_every=max(p.pretrain_steps // 2, 1), checkpoint_every=max(p.pretrain_steps // 4, 1)),
        metrics=PretrainMetricsSchema(dynamics_windows=256, policy_episodes=0)))
    return bundle


def usable_cached(bundle: Path) -> bool:
    """Whether the cache holds a readable ``bundle``; an unreadable one (e.g. truncated by a full disk) is moved
    aside to ``models.pt.unreadable`` (kept, not deleted) so that the stage rebuilds it."""
    from dgacrl.train.bundle import BundleError

    if not bundle.is_file():
        return False
    try:
        load_bundle(bundle)
        return True
    except BundleError as err:
        aside = bundle.with_name(bundle.name + ".unreadable")
        os.replace(bundle, aside)
        log(f"WARNING: the cached {bundle} is unreadable ({err}); moved to {aside}, rebuilding it", logging.WARNING)
        return False


def pretrain_cache_key(cfg: ImproveConfig) -> str:
    """Cache key of the human-pretrained bundle: the corpus (size, mixture) and the training settings, not
    the task or robot, so runs of every task share one model pretrained on one mixture (e.g. ``[all]``).
    The Box-family default mixture adds nothing to it; ``SIM_VERSION`` (the simulation that records the corpus) does."""
    from dgacrl.config import HumanVariabilityConfig, RecordHumanConfig, parse_mixture
    from dgacrl.envs import SIM_VERSION

    p = cfg.profile
    parts = ["pretrain", p.human_episodes, p.pretrain_steps, p.batch_size, cfg.model, {"sim_version": SIM_VERSION}]
    mixture = cfg.human_mixture_weights()
    if mixture != parse_mixture(RecordHumanConfig().mixture):
        parts.append(sorted(mixture.items()))
    variability = asdict(cfg.human_variability)
    if variability != asdict(HumanVariabilityConfig()):  # the defaults add nothing: existing caches stay valid
        parts.append({"human_variability": variability})
    return _cache_key(*parts)


def check_task_instruction(cfg: ImproveConfig, bundle: Path) -> Path:
    """``bundle`` if its instruction vocabulary holds the task's instruction (the BC demos, rollouts and
    evaluation are conditioned on it); else ``ValueError`` saying how to get a bundle that does."""
    vocab = load_bundle(bundle)[1]["vocab"]
    instruction = task_instruction(cfg)
    if instruction not in vocab:
        raise ValueError(
            f"The human-pretrained bundle {bundle} does not know the instruction of task={cfg.task!r} "
            f"({instruction!r}); its vocabulary has {len(vocab)}: {list(vocab)}. Pretrain on a human corpus "
            f"that contains the task: pretrained=null with human_mixture=[all] (or [{cfg.task},...]; a small "
            "profile.human_episodes may also miss it), or pass a bundle pretrained on such a corpus.")
    return bundle


# --- stage 2: autonomous robot adaptation -----------------------------------------------------------
def stage_adapt(cfg: ImproveConfig, pretrained: Path) -> Path:
    """The robot-adapted bundle, from the cache (filled under a lock) or adapted into it."""
    p = cfg.profile
    if p.adapt_episodes == 0 or p.adapt_steps == 0:
        return pretrained
    root = Path(cfg.cache) / f"adapt_{cfg.robot}_{adapt_cache_key(cfg, pretrained)}"
    with cache_lock(root):  # a run beside this one that needs the same adaptation waits for it
        return _fill_adapt_cache(cfg, pretrained, root)


def adapt_cache_key(cfg: ImproveConfig, pretrained: Path) -> str:
    """Cache key of the adapted bundle: the pretrained bundle's *content* (not its path or mtime), the robot, the
    adaptation budget, the training seed (adaptation trains with ``seed=cfg.seed``) and ``SIM_VERSION`` (the robot
    episodes it records)."""
    from dgacrl.envs import SIM_VERSION

    p = cfg.profile
    return _cache_key("adapt", file_digest(pretrained), cfg.robot, p.adapt_episodes, p.adapt_steps, p.batch_size,
                      cfg.seed, {"sim_version": SIM_VERSION})


def _fill_adapt_cache(cfg: ImproveConfig, pretrained: Path, root: Path) -> Path:
    from dgacrl.improve.adaptation import adapt_models, collect_adaptation_episodes
    from dgacrl.improve.proposer import AffordanceProposer

    p = cfg.profile
    bundle = root / "models.pt"
    if usable_cached(bundle):
        log(f"adapted models from the cache: {bundle}")
        return bundle
    from dgacrl.data.episode import list_episodes, load_episode

    models, info = load_bundle(pretrained)
    ep_dir = root / "episodes"
    have = len(list_episodes(ep_dir)) if ep_dir.is_dir() and any(ep_dir.glob("episode_*")) else 0
    if have < p.adapt_episodes:  # resumable: collect only what is missing
        log(f"robot adaptation: {p.adapt_episodes - have} autonomous episodes on {cfg.robot} "
            "(instruction proposer + open-loop pre-contact + frozen human policy)")
        collect_adaptation_episodes(models, info, p.adapt_episodes - have, embodiment=cfg.robot,
                                    seed=ADAPT_SEEDS + have, out_dir=ep_dir,
                                    proposer=AffordanceProposer(vocabulary=info["vocab"]))
    episodes = [load_episode(e) for e in list_episodes(ep_dir)][: p.adapt_episodes]
    n_succ = sum(bool(m["success"]) for _, m in episodes)
    log(f"adaptation episodes: {n_succ}/{len(episodes)} succeeded; adapting f, V for {p.adapt_steps} steps (TD x10)")
    adapt_models(models, episodes, info, p.adapt_steps, batch_size=p.batch_size, td_weight=10.0, out=root,
                 seed=cfg.seed)  # writes root/models.pt
    return bundle


# --- helpers of the task stages ----------------------------------------------------------------------
#: the fields of ``evaluate_policy``'s result (what a stage's evaluation records, ``last_stage_eval`` reuses)
EVAL_FIELDS = ("success_rate", "successes", "episodes", "ci95", "invalid")


def evaluate_policy(cfg: ImproveConfig, models, info, episodes: int, first_seed: int, guidance: float,
                    desc: str) -> dict:
    """Success of the policy on evaluation seeds ``first_seed, ...`` (≥ EVAL_SEED_BASE)."""
    if first_seed < EVAL_SEED_BASE:
        raise ValueError(f"evaluation seed {first_seed} overlaps the training seeds (< {EVAL_SEED_BASE}).")
    policy = make_policy(models["policy"], info, task_instruction(cfg), guidance=guidance, execute=cfg.execute)
    _, stats = record(rollout_env(cfg, info), policy, list(range(first_seed, first_seed + episodes)), "eval",
                      desc=desc, workers=cfg.workers, frames=False)
    lo, hi = stats.ci95
    return dict(zip(EVAL_FIELDS, (stats.success_rate, stats.successes, stats.episodes, [lo, hi], stats.invalid),
                    strict=True))


def last_stage_eval(stages, method, profile, current: Path) -> dict | None:
    """The evaluation of the run's last stage (the last iteration, or BC without a loop) when it already is the
    final one: the same policy bundle ``current`` on ``profile.eval_episodes`` seeds from the same first
    evaluation seed, with the guidance the final evaluation uses. ``None`` otherwise (e.g. fewer stage episodes)."""
    name = f"iter{profile.iterations}" if method.loop and profile.iterations > 0 else "bc"
    last = stages.done(name)
    if not last or last.get("episodes") != profile.eval_episodes or Path(last.get("bundle", "")) != Path(current):
        return None
    return {k: last[k] for k in EVAL_FIELDS if k in last}


def policy_videos(cfg: ImproveConfig, out: Path, policies: list[tuple[str, Path, float]]) -> list[dict]:
    """GIFs of each policy ``(label, bundle, guidance)`` on the first ``cfg.gifs`` evaluation seeds, the same seeds
    for every policy, each the episode its evaluation ran on that seed (``PolicyActor.reset(seed)`` draws the
    deployed module's noise): ``out/videos/LABEL_seedS.gif`` (head camera, 96x128, every 2nd step), listed with their outcomes in
    ``out/videos/videos.json``, which a resumed run reuses. ``[]`` with ``gifs=0``."""
    if cfg.gifs <= 0:
        return []
    index = out / "videos" / "videos.json"
    if index.is_file():
        return read_json(index, "it lists the report's policy videos; delete the videos/ directory to render "
                                "them again.")["videos"]
    from dgacrl.eval.rollout import run_episode, write_video
    from dgacrl.improve.rollouts import make_actor

    rows = []
    for label, bundle, guidance in policies:
        models, info = load_bundle(bundle)
        env = run_env(cfg, info)
        try:  # the videos are optional: a machine without an OpenGL backend gets the run without them
            env.reset(seed=cfg.eval_seed)
            env.unwrapped.render_camera(96, 128)
        except Exception as err:  # noqa: BLE001 - MuJoCo's renderers raise several types (FatalError, RuntimeError, ...)
            env.close()
            log(f"policy videos skipped: the head camera cannot render here ({type(err).__name__}: {err}); set "
                f"MUJOCO_GL to a backend this machine has (egl, osmesa, glfw) or gifs=0", logging.WARNING)
            return []
        actor = make_actor(models["policy"], info, task_instruction(cfg), guidance=guidance, execute=cfg.execute)
        try:
            for seed in range(cfg.eval_seed, cfg.eval_seed + cfg.gifs):
                frames: list = []
                ep = run_episode(env, actor.act, seed, reset=lambda s=seed: actor.reset(s), frames=frames,
                                 frame_size=(96, 128), frame_every=2)
                path = write_video(frames, str(out / "videos" / f"{label}_seed{seed}.gif"))
                rows.append({"policy": label, "seed": seed, "success": bool(ep.get("success", False)),
                             "steps": int(ep["steps"]), "path": relative_to_run(out, path)})
        finally:
            env.close()
    write_json_atomic(index, {"videos": rows})
    log(f"policy videos: {', '.join(r['path'] for r in rows)}")
    return rows


def _with_policy(bundle: Path, policy, out: Path, extra: dict) -> Path:
    models, info = load_bundle(bundle)
    models["policy"].load_state_dict(policy.state_dict())
    return save_bundle(out, models, info["config"], info["window"], info["vocab"], extra=extra)


# --- the run -------------------------------------------------------------------------------------------
def run_improve(cfg: ImproveConfig) -> dict:
    from dgacrl.data.experience import ExperienceStore
    from dgacrl.experts import make_expert

    cfg.validate()
    torch.set_num_threads(cfg.threads)
    method = get_method(cfg.method)
    redo_targets(cfg, method)  # an unknown redo= stage, before any work
    expert = method.repair == EXPERT_REPAIR  # method=dagger: the scripted expert relabels restored failed states
    if expert:
        from dgacrl.improve.oracle import RESUME_PHASE

        if cfg.task not in RESUME_PHASE:
            raise ValueError(f"method=dagger resumes the scripted expert at failed states of {sorted(RESUME_PHASE)} "
                             f"only, not task={cfg.task}: add its subgoal -> phase names to RESUME_PHASE "
                             "(dgacrl/improve/oracle.py) or choose another method.")
    if (cfg.dgac.scorer != "learned" and method.repair is not None) or expert:  # these restore failed states
        from dgacrl.improve.sim_scorer import check_can_snapshot

        env = run_env(cfg, None)
        try:
            if expert:
                check_can_snapshot(env, who="method=dagger", instead="choose another method")
            else:
                check_can_snapshot(env, cfg.dgac.scorer)
        finally:
            env.close()
    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    config = {"task": cfg.task, "robot": cfg.robot, "method": cfg.method, "seed": cfg.seed,
              "profile": asdict(cfg.profile), "model": cfg.model, "policy_init": cfg.policy_init,
              "human_mixture": None if cfg.human_mixture is None else list(cfg.human_mixture),
              "dgac_scorer": scorer_identity(cfg, method), "value_folds": cfg.value_folds,
              "cfgrl_label": cfg.cfgrl.label, "dgac_reference_frame": cfg.dgac.reference_frame,
              "settings": run_settings(cfg)}
    stages = Stages(out, json.loads(json.dumps(config, default=str)))
    redo = begin_redo(cfg, method, out, stages)
    if stages.state["done"]:
        log(f"resuming {out}: done stages {', '.join(stages.state['done'])} are skipped")
    p, t_start = cfg.profile, time.perf_counter()
    base_seed = cfg.seed * SEED_STRIDE
    timings: dict[str, float] = {}

    def timed(name, fn):
        t0 = time.perf_counter()
        result = fn()
        timings[name] = time.perf_counter() - t0
        return result

    pretrained = timed("pretrain", lambda: stage_pretrain(cfg))
    adapted = timed("adapt", lambda: stage_adapt(cfg, pretrained))
    models, info = load_bundle(adapted)
    store = ExperienceStore.open(out / "store", _fingerprint(cfg, info), create=True)
    finish_redo(out, redo, store, stages.state["done"], cfg.wandb)

    # --- 25 successful expert demos (teleoperation surrogate) -> D_succ, I = 1 -------------------------
    if not stages.done("demos"):
        from dgacrl.eval.policy_module import StepActorModule

        env = run_env(cfg, info)
        demo_expert = make_expert(env, noise=p.demo_noise, seed=base_seed + DEMO_SEEDS)
        expert = StepActorModule(demo_expert.act, demo_expert.reset)
        demos, seed = [], base_seed + DEMO_SEEDS
        while len(demos) < p.demos:  # the expert's generator goes on from call to call: one in-process worker
            need = p.demos - len(demos)
            eps, _ = record(rollout_env(cfg, info), expert, list(range(seed, seed + need)), "demo", keep="success",
                            workers=1)
            demos += eps
            seed += need
            if seed - base_seed > 20 * p.demos:
                raise RuntimeError(f"the expert succeeded only {len(demos)} times in {seed - base_seed} tries; "
                                   f"lower profile.demo_noise={p.demo_noise}.")
        env.close()
        for td, meta in demos:
            store.add_episode(td, meta, save=False)
        store.save()
        stages.finish("demos", {"episodes": len(demos)})
    log(f"store: {store.counts()}")

    window = info["window"]
    vocab = info["vocab"]

    # --- policy initialization: BC on the demos from the human-pretrained policy, I = 1 ---------------
    bc_bundle = out / "bc" / "models.pt"
    if not stages.done("bc"):
        demo_set = EpisodeWindows.from_store(store, (SUCCESS,), replace(window, indicator=1), vocab, sources="demo")
        bc_steps = method.bc_steps(p)
        log(f"BC initialization on {demo_set.num_episodes} demos ({len(demo_set)} windows), {bc_steps} steps")
        policy = timed("bc", lambda: train_policy(cfg, pretrained, demo_set, out / "bc", "bc", bc_steps))
        _with_policy(adapted, policy, bc_bundle, {"stage": "bc"})
        models, info = load_bundle(bc_bundle)
        ev = evaluate_policy(cfg, models, info, p.eval_episodes, cfg.eval_seed, 1.0, "eval bc")  # the baseline
        stages.finish("bc", {**ev, "bundle": str(bc_bundle)})
        write_run_log(out, stages.state["done"], cfg.wandb)
        log(f"BC policy: success {ev['successes']}/{ev['episodes']}")
    current = bc_bundle
    guidance = 1.0

    if method.loop:
        for k in range(1, p.iterations + 1):
            name = f"iter{k}"
            done = stages.done(name)
            if done:
                current, guidance = Path(done["bundle"]), done["guidance"]
                continue
            t0 = time.perf_counter()
            init = pretrained if cfg.policy_init == "pretrained" else current
            result = run_iteration(cfg, method, k, store, current, init, out / name,
                                   seeds=list(range(base_seed + ROLLOUT_SEEDS + 1000 * k,
                                                    base_seed + ROLLOUT_SEEDS + 1000 * k + p.rollouts_per_iter)),
                                   guidance=guidance)
            models, info = load_bundle(result["bundle"])
            guidance = result["guidance"]
            episodes = p.eval_episodes if k == p.iterations else p.stage_eval_episodes  # the last: the final policy
            ev = evaluate_policy(cfg, models, info, episodes, cfg.eval_seed, guidance, f"eval {name}")
            timings[name] = time.perf_counter() - t0
            stages.finish(name, {**ev, **result})
            write_run_log(out, stages.state["done"], cfg.wandb)
            current = Path(result["bundle"])
            log(f"{name}: rollouts {result['rollouts']['successes']}/{result['rollouts']['episodes']} succeeded; "
                f"policy now {ev['successes']}/{ev['episodes']}")

    # --- final evaluation ------------------------------------------------------------------------------
    if not stages.done("final"):
        ev = last_stage_eval(stages, method, p, current)
        if ev is not None:
            log(f"final evaluation: the last stage's ({ev['successes']}/{ev['episodes']}, the same policy on the "
                "same evaluation seeds)")
        else:
            models, info = load_bundle(current)
            ev = evaluate_policy(cfg, models, info, p.eval_episodes, cfg.eval_seed, guidance, "final eval")
        stages.finish("final", {**ev, "bundle": str(current), "guidance": guidance, "first_eval_seed": cfg.eval_seed})
    final = stages.done("final")
    save_bundle(out / "final_policy.pt", *_reload(current), extra={"stage": "final", "guidance": guidance,
                                                                   "method": cfg.method, "seed": cfg.seed})
    store.close()
    videos = timed("videos", lambda: policy_videos(cfg, out, [("bc", bc_bundle, 1.0), ("final", current, guidance)]))
    results = build_results(cfg, stages, final)
    results["seconds"] = stages.add_seconds({**timings, "total": time.perf_counter() - t_start})
    write_json_atomic(out / "results.json", results)
    from dgacrl.eval.report import verdict, write_report

    write_report(out, results, videos)
    write_run_log(out, stages.state["done"], cfg.wandb)
    lo, hi = final["ci95"]
    log(f"done: BC {results['stages']['bc']['success_rate']:.0%} -> final {final['success_rate']:.0%} "
        f"(95% CI {lo:.0%}-{hi:.0%}, {final['episodes']} eval episodes); {out / 'results.json'}")
    log(f"verdict: {verdict(results)}")
    return results


def _reload(bundle: Path):
    models, info = load_bundle(bundle)
    return models, info["config"], info["window"], info["vocab"]


def policy_updates(cfg: ImproveConfig) -> int:
    """Policy updates behind the run's final policy: its BC stage, plus one extraction per iteration."""
    from dgacrl.improve.methods import extraction_steps

    method = get_method(cfg.method)
    p = cfg.profile
    return method.bc_steps(p) + (p.iterations * extraction_steps(p) if method.loop else 0)


def build_results(cfg: ImproveConfig, stages: Stages, final: dict) -> dict:
    """``results.json`` (schema in the issue / docs/improvement.md)."""
    st = {}
    for name in ["bc"] + [f"iter{k}" for k in range(1, cfg.profile.iterations + 1)]:
        d = stages.done(name)
        if d:
            st[name] = {"success_rate": d["success_rate"], "successes": d["successes"], "episodes": d["episodes"],
                        "invalid": d.get("invalid", 0)}  # unstable episodes: counted as failures
            if "rollouts" in d:
                st[name]["rollouts"] = d["rollouts"]
    results = {"task": cfg.task, "robot": cfg.robot, "method": cfg.method, "seed": cfg.seed,
               "profile": cfg.profile.name, "policy_init": cfg.policy_init, "execute": cfg.execute,
               "human_mixture": None if cfg.human_mixture is None else [str(m) for m in cfg.human_mixture],
               "eval_episodes": final["episodes"],
               "policy_updates": policy_updates(cfg), "stages": st,
               "final": {"success_rate": final["success_rate"], "ci95": final["ci95"],
                         "successes": final["successes"], "invalid": final.get("invalid", 0),
                         "first_eval_seed": final.get("first_eval_seed", cfg.eval_seed),  # the seeds it ran on
                         "guidance": final.get("guidance", 1.0)}}
    dg = [stages.done(f"iter{k}").get("dgac") for k in range(1, cfg.profile.iterations + 1)
          if stages.done(f"iter{k}") and stages.done(f"iter{k}").get("dgac")]
    if dg:
        tot = {k: sum(d[k] for d in dg) for k in ("failed_states", "recoverable", "repaired")}
        secs = sum(d["seconds"] for d in dg)
        results["dgac"] = {**tot, "corrections_per_s": tot["failed_states"] / secs if secs else float("nan"),
                           "scorer": dg[0].get("scorer", "learned"),
                           "scored_states": sum(d.get("scored_states", 0) for d in dg),
                           "scorer_seconds": sum(d.get("scorer_seconds", 0.0) for d in dg), "per_iteration": dg}
    return results
