"""One self-improvement iteration (paper, "Iterative Self-Improvement Loop"):

rollouts of π → D_succ / D_fail; fine-tune f, V on all data (TD ×10); DGAC repairs failed states
(methods with a repair mode) → D_repair; advantages Â (Eq. advantage) on D_succ ∪ D_repair; the policy
is re-extracted from the human-pretrained initialization — CFGRL/RECAP with I = 1[Â > ε70], or AWR.

Each step leaves its artifact under ``out`` (``progress.json``), so a crashed iteration resumes.
"""

from __future__ import annotations

import copy
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import torch

from dgacrl import keys
from dgacrl.data.experience import FAIL, SUCCESS
from dgacrl.data.windows import EpisodeWindows, LabeledWindows
from dgacrl.improve.crossfit import CrossFitValue, crossfit_report, fit_crossfit_values
from dgacrl.improve.methods import EXPERT_REPAIR, Method, extraction_steps
from dgacrl.improve.policy_update import extraction_indicator, extraction_sampling, train_policy
from dgacrl.improve.run_files import write_json_atomic
from dgacrl.improve.run_setup import log, rollout_env, run_env, task_instruction, trainer_settings
from dgacrl.improve.rollouts import make_policy, record
from dgacrl.train.bundle import load_bundle, save_bundle
from dgacrl.train.module import LossWeights


class Progress:
    """Finished steps of one iteration (``out/progress.json``, atomic)."""

    def __init__(self, out: Path):
        self.path = out / "progress.json"
        self.state = json.loads(self.path.read_text()) if self.path.is_file() else {}

    def get(self, step: str):
        return self.state.get(step)

    def mark(self, step: str, value) -> None:
        self.state[step] = value
        write_json_atomic(self.path, self.state)


def collect_rollouts(cfg, models, info, store, k: int, seeds: list[int], guidance: float) -> dict:
    """Roll out the current policy on training seeds; route episodes to D_succ / D_fail."""
    policy = make_policy(models["policy"], info, task_instruction(cfg), guidance=guidance, execute=cfg.execute)
    episodes, stats = record(rollout_env(cfg, info), policy, seeds, f"rollout_iter{k}", desc=f"rollouts iter{k}",
                             workers=cfg.workers)
    for td, meta in episodes:
        store.add_episode(td, meta, save=False)
    store.save()  # one commit: a crash before it leaves the store as it was
    return {"successes": stats.successes, "episodes": stats.episodes, "invalid": stats.invalid}


def finetune_dynamics_value(cfg, models, info, all_set: EpisodeWindows, out: Path, steps: int) -> None:
    """Fine-tune f and V on all collected data (paper: TD loss ×10), in place."""
    from dgacrl.train.fit import fit

    if steps <= 0:
        return
    fit(models, all_set, LossWeights(policy=0.0, dynamics=1.0, value=1.0, td=10.0), steps, str(out),
        trainer_settings(cfg), seed=cfg.seed)


def stride_frames(all_set: EpisodeWindows, stride: int, episodes: torch.Tensor) -> torch.Tensor:
    """Global indices ``[F]`` of every ``stride``-th frame of the episodes selected by ``episodes [E]`` (bool per
    episode of ``all_set``), without their terminal frames (a terminal frame's chunk is never played)."""
    step = all_set.frame_step
    last = step == all_set.ep_len[all_set.frame_episode] - 1
    return torch.nonzero(episodes[all_set.frame_episode] & ~last & (step % stride == 0)).squeeze(-1)


def failed_frames(all_set: EpisodeWindows, stride: int) -> torch.Tensor:
    """``stride_frames`` of the failed episodes of ``all_set``: the states DGAC repairs."""
    return stride_frames(all_set, stride, ~all_set.ep_success)


def repair_failed_states(cfg, method: Method, models, all_set: EpisodeWindows, store, info: dict | None = None,
                         guidance: float = 1.0, crossfit: CrossFitValue | None = None,
                         failed: torch.Tensor | None = None) -> tuple[dict, dict]:
    """DGAC over the failed windows (every ``repair_stride``-th frame, or the global window indices ``failed [R]``
    of failed episodes' frames that an analysis tool chooses), D_succ windows as references.

    ``store``: the run's experience store, whose D_repair becomes these repairs (None: not stored, for analysis
    tools). Candidates are scored by ``cfg.dgac.scorer`` (``learned``: V(f(o, a)), the method; ``simulator`` /
    ``rollout``: executed in the simulator from the restored failed state, ``improve/sim_scorer.py``; they
    need the bundle's ``info``, and the rollout continues with the current policy at ``guidance``).
    Returns ``(relabels, stats)`` with ``relabels`` = {"index" [R] global window indices of ``all_set``,
    "action_chunk" [R, H, 20], "repaired" [R], "value_gain" [R]} and ``stats`` the transform's counts plus
    the scorer's (``scorer``, ``scored_states``, ``scorer_seconds``, ...). With ``crossfit`` the failed states
    of fold k are gated and scored by V_k, with the reference bank valued by the same V_k (improve/crossfit.py).
    """
    from dgacrl.dgac import DGACConfig, DGACTransform

    succ_frames = all_set.ep_success[all_set.frame_episode]
    if failed is None:
        failed = failed_frames(all_set, cfg.profile.repair_stride)
    elif succ_frames[failed].any():
        raise ValueError("repair_failed_states: `failed` holds frames of successful episodes; DGAC repairs failed ones.")
    reference = torch.nonzero(succ_frames).squeeze(-1)
    empty = {"index": failed[:0], "action_chunk": torch.zeros(0), "repaired": torch.zeros(0, dtype=torch.bool),
             "value_gain": torch.zeros(0)}
    if len(failed) == 0:
        if store is not None:  # no repairs this iteration: the previous iteration's D_repair must not stay
            store.clear_repairs()
        return empty, {"failed_states": 0, "recoverable": 0, "repaired": 0, "seconds": 0.0,
                       "scorer": cfg.dgac.scorer, "scored_states": 0}
    d = cfg.dgac
    transform = DGACTransform(models["policy"], models["dynamics"], models["value"],
                              DGACConfig.from_schema(d, selection=method.repair, seed=cfg.seed))
    references = all_set.__getitems__(reference)
    if crossfit is None:
        passes = [(models["value"], failed)]
    else:  # fold k's failed states by V_k, fold after fold
        fold = crossfit.fold[all_set.frame_episode[failed]]
        passes = [(crossfit.fold_value(k), failed[fold == k]) for k in range(crossfit.folds)]
        failed = torch.cat([idx for _, idx in passes])
    if crossfit is None:
        transform.set_reference(references)

    def run(scorer):
        transform.manual_seed(cfg.seed)  # every pass draws the same candidates
        transform.reset_stats()
        transform.scorer = scorer
        t0 = time.perf_counter()
        outs = []
        for value, states in passes:
            if crossfit is not None:
                transform.value = value
                transform.set_reference(references)  # the bank's values from the same V_k
                if scorer is not None:
                    scorer.value = value
            outs += [transform(all_set.__getitems__(chunk)) for chunk in states.split(d.batch_size) if len(chunk)]
        return torch.cat(outs), time.perf_counter() - t0

    env, scorer, eligible = None, None, []
    try:
        if d.scorer != "learned":
            if info is None:
                raise ValueError(f"dgac.scorer={d.scorer} needs the bundle's info to build the env")
            env, scorer = simulator_scorer(cfg, models, info, all_set, guidance)
            if d.scorer == "rollout" and d.rollout_states is not None:
                scorer.states = set()  # a first pass lists the states that reach scoring (the gate's output)
                run(scorer)
                eligible = list(scorer.asked)
                scorer.states = rollout_subsample(eligible, d.rollout_states, cfg.seed)
                scorer.reset_stats()
        td, seconds = run(scorer)
    finally:
        if env is not None:
            env.close()
    if store is not None:
        store_repairs(store, all_set, td)
    stats = transform.stats()
    stats["seconds"] = seconds
    stats["failed_states"] = int(len(failed))
    stats["corrections_per_s"] = len(failed) / seconds if seconds else float("nan")
    stats = {k: (float(v) if isinstance(v, float) else int(v)) for k, v in stats.items()}
    if scorer is None:  # the learned scorer scores every state that reaches candidate generation
        stats.update(scorer="learned", scored_states=stats["recoverable"] if method.repair != "none" else 0)
    else:
        stats.update(scorer.stats())
        if d.scorer == "rollout":
            stats["rollout_states"] = d.rollout_states
            stats["eligible_states"] = len(eligible) if d.rollout_states is not None else stats["scored_states"]
    relabels = {"index": failed, "action_chunk": td[keys.ACTION_CHUNK], "repaired": td[keys.REPAIRED],
                "value_gain": td[keys.VALUE_GAIN]}
    return relabels, stats


def store_repairs(store, all_set: EpisodeWindows, td) -> None:
    """D_repair in the store: the relabeled windows ``td [R]`` of ``all_set`` (``REPAIR_KEYS``), keyed by store
    episode id and frame; the previous iteration's D_repair is replaced."""
    from dgacrl.data.experience import store_episode_ids

    store.clear_repairs(save=False)
    ids = store_episode_ids(all_set)
    rep = td.select(keys.ACTION_CHUNK, keys.REPAIRED, keys.RECOVERABLE, keys.RETRIEVED_INDEX, keys.SIMILARITY,
                    keys.VALUE_GAP, keys.PRED_VALUE, keys.VALUE_GAIN, keys.ORIGINAL_ACTION).clone()
    rep[keys.EPISODE] = ids[td[keys.EPISODE]]
    rep[keys.STEP] = td[keys.STEP]
    store.add_repairs(rep)


def expert_repairs(cfg, all_set: EpisodeWindows, store, info: dict) -> tuple[dict, dict]:
    """``method=dagger`` (the DAgger ceiling; simulation only): the scripted expert's chunk at the failed states DGAC
    would repair (``failed_frames``, every ``repair_stride``-th), resumed where the demos would be
    (``improve/oracle.expert_corrections``, ``resume="state"``), in place of DGAC's selection. Returns
    ``(relabels, stats)`` as ``repair_failed_states`` does; D_repair in the store holds the expert's chunks (no
    reference, similarity or value: zeros)."""
    from dgacrl.improve.oracle import expert_corrections

    failed = failed_frames(all_set, cfg.profile.repair_stride)
    env = run_env(cfg, info)
    try:
        relabels, oracle = expert_corrections(env, all_set, failed, to_end=False, resume="state")
    finally:
        env.close()
    if store is not None and not len(failed):
        store.clear_repairs()  # no repairs this iteration: the previous iteration's D_repair must not stay
    elif store is not None:
        td = all_set.__getitems__(failed)
        n = len(failed)
        td[keys.ORIGINAL_ACTION] = td[keys.ACTION_CHUNK].clone()
        td[keys.ACTION_CHUNK] = relabels["action_chunk"].to(td[keys.ACTION_CHUNK].dtype)
        td[keys.REPAIRED] = relabels["repaired"]
        td[keys.RECOVERABLE] = relabels["repaired"].clone()
        td[keys.RETRIEVED_INDEX] = torch.full((n,), -1, dtype=torch.long)
        for key in (keys.SIMILARITY, keys.VALUE_GAP, keys.PRED_VALUE, keys.VALUE_GAIN):
            td[key] = torch.zeros(n)
        store_repairs(store, all_set, td)
    repaired = int(relabels["repaired"].sum())
    stats = {"failed_states": int(len(failed)), "recoverable": repaired, "repaired": repaired,
             "seconds": float(oracle.seconds), "corrections_per_s": len(failed) / oracle.seconds if oracle.seconds
             else float("nan"), "scorer": "expert", "scored_states": repaired}
    return {k: relabels[k] for k in ("index", "action_chunk", "repaired", "value_gain")}, stats


def simulator_scorer(cfg, models, info: dict, all_set: EpisodeWindows, guidance: float):
    """``(env, SimulatorScorer)`` for ``cfg.dgac.scorer`` in {simulator, rollout}: the run's env and V; for
    ``rollout`` also the current policy's actor (``guidance``, ``cfg.execute``) to continue the episodes."""
    from dgacrl.improve.rollouts import make_actor
    from dgacrl.improve.sim_scorer import SimulatorScorer

    env = run_env(cfg, info)
    instruction_id = all_set.vocab.id(task_instruction(cfg))
    actor = None
    if cfg.dgac.scorer == "rollout":
        actor = make_actor(models["policy"], info, task_instruction(cfg), guidance=guidance, execute=cfg.execute)
    try:
        return env, SimulatorScorer(cfg.dgac.scorer, env, all_set, models["value"], instruction_id, actor=actor,
                                    seed=cfg.seed)
    except Exception:
        env.close()
        raise


def rollout_subsample(states: list[tuple[int, int]], n: int, seed: int) -> set[tuple[int, int]]:
    """At most ``n`` of ``states`` (``(episode, step)``), uniformly without replacement (generator ``seed``)."""
    if len(states) <= n:
        return set(states)
    pick = torch.randperm(len(states), generator=torch.Generator().manual_seed(int(seed)))[:n]
    return {states[int(i)] for i in pick}


def extraction_labels(cfg, method: Method, models, all_set: EpisodeWindows, relabels: dict,
                      value: torch.nn.Module | None = None):
    """Advantages of every window of D_succ ∪ D_repair (or D_fail) and the method's labels -> ``ExtractionLabels``
    (``advantage.extraction_set_labels``: every window, real or repaired, scored at the dynamics model's horizon
    H - 1 with the same terms; ``cfgrl.label`` picks Â and eps; ``stats`` go to the iteration's summary).
    ``value``: the V that scores the windows (default ``models["value"]``; the loop passes the cross-fitted one)."""
    from dgacrl.improve import advantage as A

    label = A.check_label(cfg.cfgrl.label)
    subgoal = None
    if label == "subgoal":  # the episodes store no per-frame subgoal: replay them in the simulator
        from dgacrl.envs import make_env

        env = make_env(cfg.task, cfg.robot, obs={"history": all_set.cfg.history,
                                                 "n_points": int(all_set.field(keys.TRACKS, [0]).shape[1])})
        try:
            subgoal = A.replay_subgoals(env, all_set)
        finally:
            env.close()
    return A.extraction_set_labels(models["value"] if value is None else value, all_set, relabels, label,
                                   cfg.cfgrl.percentile,
                                   cfg.cfgrl.bin_steps, method.extraction, (cfg.awr.beta, cfg.awr.max_weight), subgoal)


def dgac_inputs(cfg, models: dict, crossfit: CrossFitValue | None,
                run: str | os.PathLike | None = None) -> tuple[dict, CrossFitValue | None]:
    """The models and the cross-fitted V that DGAC runs with (``dgac.value``): the iteration's own
    (``"finetuned"``), or its policy and f with the robot-adapted V of the run's BC stage (``"adapted"``:
    ``run/bc/models.pt``, ``run`` default ``cfg.out``), which has seen none of the rollouts and so needs no
    cross-fitting. The advantage labels keep the iteration's V either way."""
    if cfg.dgac.value == "finetuned":
        return models, crossfit
    adapted = Path(cfg.out if run is None else run) / "bc" / "models.pt"
    if not adapted.is_file():
        raise FileNotFoundError(f"dgac.value={cfg.dgac.value} needs the BC stage's bundle {adapted} (the robot-adapted "
                                "V); it is missing: the run's BC stage has not finished, or its directory moved.")
    return {**models, "value": load_bundle(adapted)[0]["value"].eval()}, None


def crossfit_values(cfg, current: Path, models, all_set: EpisodeWindows, out: Path) -> CrossFitValue:
    """The iteration's cross-fitted V (``cfg.value_folds`` folds): each V_k starts from the V of ``current`` (before
    this iteration's fine-tuning) and is fine-tuned ``finetune_steps`` without fold k; kept in ``out/crossfit.pt``
    so a resumed iteration judges with the same models."""
    path = out / "crossfit.pt"
    before, _ = load_bundle(current)
    if path.is_file():
        saved = torch.load(path, weights_only=True)
        if int(saved["folds"]) != cfg.value_folds:
            raise ValueError(f"{path} holds {int(saved['folds'])} folds, not value_folds={cfg.value_folds}: resume "
                             "with that value_folds or use a new out= directory.")
        values = [copy.deepcopy(before["value"]) for _ in range(cfg.value_folds)]
        for v, state in zip(values, saved["states"], strict=True):
            v.load_state_dict(state)
        return CrossFitValue([v.eval() for v in values], saved["fold"])
    crossfit = fit_crossfit_values(before["value"], models, all_set, cfg.value_folds, cfg.profile.finetune_steps,
                                   out / "crossfit", trainer_settings(cfg), seed=cfg.seed)
    tmp = path.with_name(path.name + ".tmp")
    torch.save({"folds": cfg.value_folds, "fold": crossfit.fold,
                "states": [v.state_dict() for v in crossfit.values]}, tmp)
    os.replace(tmp, path)
    return crossfit


def extraction_windows(method: Method, all_set: EpisodeWindows, repaired: torch.Tensor | None = None) -> torch.Tensor:
    """Global window indices ``[N']`` the policy is extracted from: all of ``all_set`` (D_succ ∪ D_fail, with
    D_repair's relabels), with ``method.data == "success"`` only D_succ's (success-filtered BC), with ``"repair"``
    D_succ's and the repaired windows ``repaired [N]`` (bool over ``all_set``)."""
    succ = all_set.ep_success[all_set.frame_episode]
    if method.data == "success":
        return torch.nonzero(succ).squeeze(-1)
    if method.data == "repair":
        return torch.nonzero(succ if repaired is None else succ | repaired).squeeze(-1)
    return torch.arange(len(all_set))


def run_iteration(cfg, method: Method, k: int, store, current: Path, init: Path, out: Path, seeds: list[int],
                  guidance: float) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    prog = Progress(out)
    models, info = load_bundle(current)
    window, vocab = info["window"], info["vocab"]

    rollouts = prog.get("rollouts")
    if rollouts is None:
        rollouts = collect_rollouts(cfg, models, info, store, k, seeds, guidance)
        prog.mark("rollouts", rollouts)
    log(f"iter{k}: rollouts {rollouts['successes']}/{rollouts['episodes']} succeeded; store {store.counts()}")

    all_set = EpisodeWindows.from_store(store, (SUCCESS, FAIL), replace(window, indicator=1), vocab)  # read in place

    crossfit = None
    if method.uses_values:  # f and V of this iteration (success-filtered BC needs neither)
        fv = out / "fv.pt"
        if not fv.is_file():
            log(f"iter{k}: fine-tuning f, V on {all_set.num_episodes} episodes ({len(all_set)} windows), "
                f"{cfg.profile.finetune_steps} steps (TD x10)")
            finetune_dynamics_value(cfg, models, info, all_set, out / "finetune", cfg.profile.finetune_steps)
            save_bundle(fv, models, info["config"], window, vocab, extra={"stage": f"iter{k}/fv"})
        models, info = load_bundle(fv)
        if cfg.value_folds > 1:
            crossfit = crossfit_values(cfg, current, models, all_set, out)

    # the models DGAC and its probe run with (dgac.value), loaded once
    dgac = method.repair is not None and method.repair != EXPERT_REPAIR  # DGAC itself repairs the failed states
    dgac_models, dgac_crossfit = dgac_inputs(cfg, models, crossfit) if dgac else (None, None)
    labels_path = out / "labels.pt"
    if not labels_path.is_file():
        relabels, dgac_stats = ({"index": torch.zeros(0, dtype=torch.long), "repaired": torch.zeros(0, dtype=torch.bool)},
                                None)
        if method.repair == EXPERT_REPAIR:
            log(f"iter{k}: the scripted expert relabels the failed states (method=dagger: the DAgger ceiling)")
            relabels, dgac_stats = expert_repairs(cfg, all_set, store, info)
            log(f"iter{k}: expert {dgac_stats}")
        elif dgac:
            log(f"iter{k}: DGAC ({method.repair}, dgac.value={cfg.dgac.value}) on failed states")
            relabels, dgac_stats = repair_failed_states(cfg, method, dgac_models, all_set, store, info, guidance,
                                                        dgac_crossfit)
            log(f"iter{k}: DGAC {dgac_stats}")
        labels = (extraction_labels(cfg, method, models, all_set, relabels, crossfit).to_dict()
                  if method.uses_values else {})
        if crossfit is not None:
            labels["value_crossfit"] = crossfit_report(models["value"], crossfit, all_set, seed=cfg.seed).to_dict()
        torch.save({"labels": labels, "relabels": relabels, "dgac": dgac_stats}, labels_path)
    else:  # resumed: the labels of the interrupted run
        saved = torch.load(labels_path, weights_only=True)
        labels, relabels, dgac_stats = saved["labels"], saved["relabels"], saved["dgac"]
        if labels.get("label", "paper") != cfg.cfgrl.label:
            raise ValueError(f"{labels_path} was labeled with cfgrl.label={labels.get('label', 'paper')!r}, not "
                             f"{cfg.cfgrl.label!r}: resume with that label or use a new out= directory.")

    # the probe judges the f and V DGAC used, with the policy that collected this iteration's rollouts
    probe = None
    if dgac and cfg.profile.probe_states > 0:
        log(f"iter{k}: counterfactual probe on {cfg.profile.probe_states} held-out states")
        probe = iteration_probe(cfg, dgac_models, info, store, out, guidance)

    chunk, relabeled = training_repairs(store, all_set, relabels)
    idx = extraction_windows(method, all_set, relabeled)

    def subset(x):
        return None if x is None else x[idx]

    train_set = LabeledWindows(all_set, idx, indicator=subset(extraction_indicator(cfg, labels.get("indicator"))),
                               weight=subset(labels.get("weight")), action_chunk=subset(chunk),
                               relabeled=subset(relabeled),
                               sampling_weight=subset(extraction_sampling(cfg, all_set, relabeled)))
    steps = extraction_steps(cfg.profile)
    log(f"iter{k}: policy extraction ({method.extraction}) on {len(idx)} windows ({method.data}), {steps} steps")
    policy = train_policy(cfg, init, train_set, out / "policy", method.extraction, steps)
    models["policy"].load_state_dict(policy.state_dict())
    bundle = save_bundle(out / "models.pt", models, info["config"], window, vocab, extra={"stage": f"iter{k}"})
    new_guidance = cfg.guidance if method.extraction == "cfgrl" else 1.0
    summary = {"bundle": str(bundle), "guidance": new_guidance, "rollouts": rollouts,
               "windows": len(idx), "epsilon": labels.get("epsilon"),
               "labels": labels.get("stats"), "value_crossfit": labels.get("value_crossfit")}
    if dgac_stats is not None:
        summary["dgac"] = dgac_stats
    if probe is not None:
        summary["probe"] = probe
    return summary


def training_repairs(store, all_set: EpisodeWindows, relabels: dict) -> tuple:
    """What the policy trains on from D_repair: ``(action_chunk [N, H, 20], relabeled [N])`` over ``all_set``, read
    from the store's D_repair (``data/experience.repair_labels``), or ``(None, None)`` when it is empty. Raises if
    D_repair is not this iteration's relabeling ``relabels`` (other windows or other repaired flags), e.g. a store
    changed behind a resumed iteration."""
    from dgacrl.data.experience import ExperienceStoreError, repair_labels, window_index

    repairs = store.repairs()
    if not repairs.batch_size[0] and not len(relabels["index"]):
        return None, None
    chunk, relabeled = repair_labels(all_set, repairs)
    stored, listed, expected = (torch.zeros(len(all_set), dtype=torch.bool) for _ in range(3))
    if repairs.batch_size[0]:
        stored[window_index(all_set, repairs[keys.EPISODE], repairs[keys.STEP])] = True
    listed[relabels["index"]] = True
    expected[relabels["index"]] = relabels["repaired"].to(torch.bool)
    if not torch.equal(stored, listed) or not torch.equal(relabeled, expected):
        raise ExperienceStoreError(
            f"D_repair of the store at {store.root} holds {int(stored.sum())} windows ({int(relabeled.sum())} "
            f"repaired), but this iteration relabeled {len(relabels['index'])} ({int(expected.sum())} repaired): the "
            "store was changed behind the iteration. Redo it (`dgacrl improve ... redo=iterK`).")
    return chunk, relabeled


def iteration_probe(cfg, models, info: dict, store, out: Path, guidance: float) -> dict:
    """The counterfactual probe (eval/probe.py) of this iteration's f and V on ``profile.probe_states`` held-out
    states, D_succ as the reference bank; kept in ``out/probe.json`` so a resumed iteration does not redo it."""
    from dgacrl.eval.probe import probe_summary

    path = out / "probe.json"
    if path.is_file():
        return json.loads(path.read_text())
    result = probe_summary(cfg, models, info, store.episodes("success", require=True), guidance,
                           states=cfg.profile.probe_states)
    write_json_atomic(path, result)
    return result
