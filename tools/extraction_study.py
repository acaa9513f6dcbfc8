"""What does one iteration's policy extraction make of its data? Re-extract a run's iteration several ways.

The loop's gain is decided by two things: which windows DGAC repairs and which windows the extraction
treats as "improvement" (I = 1). This tool holds the first fixed (the run's own rollouts, f, V and DGAC
repairs of iteration k, ``iterK/labels.pt``) and re-trains the policy of that iteration under several
extractions, each from the policy the iteration started from (``policy_init=previous``; the run's own
init otherwise), with the run's budget, and evaluates each on **tuning seeds** (``TUNE_SEED_BASE``..,
disjoint from training and from the evaluation seeds the results tables use):

- ``start``: the policy the iteration started from, not re-trained (the reference);
- ``bc_demos``: plain BC on the demos alone for the extraction budget (compute-matched control);
- ``filtered``: plain BC on D_succ, the demos and the successful rollouts (success-filtered BC);
- ``bc_all``: plain BC on every window of the iteration (demos and all rollouts);
- ``contrast``: ``bc_demos`` and ``bc_all`` trained apart and sampled with guidance from the second towards the
  first at each ``--guidance`` (``models/contrast.py``: CFG whose branches cannot mix; w = 1 is ``bc_demos``);
- ``bc_repair``: plain BC on the demos and DGAC's repaired windows (their corrected chunks), nothing else: is a
  repair as good a supervision as a demo?
- ``bc_failed``: its control, the demos and every failed state DGAC processed (repaired or not) with their own
  (failing) chunks: what the repairs change;
- ``LABEL`` (one of ``cfgrl.label``'s, e.g. ``paper``, ``per_step_cost``, ``outcome``): the CFGRL extraction on
  D_succ ∪ D_fail with the run's repairs and that label, evaluated at each ``--guidance``;
- ``LABEL-norepair``: the same without DGAC's repairs (RECAP's data: the failed windows as rolled out).

``--repair SCORER`` redoes iteration k's DGAC before the extractions, with ``dgac.scorer=SCORER`` (``learned``,
or the simulation-only ``simulator`` / ``rollout`` ceilings, docs/improvement.md) and the ``--set dgac.*=...``
overrides (e.g. ``dgac.delta_s=0``), on the same failed states; the run's own store and labels are not touched.

``--oracle expert`` replaces the repairs by the scripted expert's chunk at the same states (the DAgger ceiling of
DGAC's relabeling; ``--oracle-offset CM`` moves it by CM: how exact must a correction be?), ``--oracle reference``
by the chunk of the successful frame whose moved chunk is nearest the expert's in position, rotation and closure
(the best correction the reference bank holds), ``--oracle planner`` by a correction planned without the expert
(the adaptation controller's pre-contact motion to the afforded contact, then a grasp: ``oracle.PlannedCorrection``);
``--before STEP`` keeps only the states before STEP (for the oracle and for ``--repair``).

``--extra-rollouts N`` adds N more rollouts of the iteration's policy (on the next training seeds of the iteration,
after the run's own ``rollouts_per_iter``) to its data, in memory: what would more of the loop's own data be worth?
It needs variants that do not read the run's stored repairs (``start``, ``bc_demos``, ``filtered``, ``bc_all``,
``contrast``, ``LABEL-norepair``) or ``--repair``; the cross-fitted V, where a variant needs it, is then fitted anew
outside the run.

    python tools/extraction_study.py RUN --iteration 1 --variants start,filtered,paper,outcome \
        --episodes 50 --guidance 1.0,1.5 [--steps 3000] [--repair simulator --set dgac.delta_s=0] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import torch

from dgacrl import keys
from dgacrl.config import parse_assignments
from dgacrl.improve.advantage import LABELS


#: variants that train on the iteration's episodes alone (no stored repair, no label): they work with --extra-rollouts
EPISODE_VARIANTS = ("start", "bc_demos", "filtered", "bc_all", "contrast")


def parse_variants(text: str) -> list[str]:
    """``"start,filtered,paper"`` -> the list, each checked (``ValueError`` names the valid ones)."""
    names = [v.strip() for v in text.split(",") if v.strip()]
    valid = EPISODE_VARIANTS + ("bc_repair", "bc_failed") + LABELS + tuple(f"{lab}-norepair" for lab in LABELS)
    bad = [v for v in names if v not in valid]
    if bad or not names:
        raise ValueError(f"unknown variant(s) {bad or text!r}; choose from {', '.join(valid)}.")
    return names


def branch_losses(policy, windows, groups: dict, n: int = 512, draws: int = 4, seed: int = 0) -> dict:
    """Does the extracted policy separate its indicator? The flow-matching loss ``L_pi`` of ``policy`` on up to ``n``
    windows of each group (``{name: global indices [M]}`` of ``windows``, e.g. demo / own successes / failed), the
    same noise and flow times under I = 1, 0 and null, averaged over ``draws`` draws -> ``{"demo/I=1": loss, ...}``.
    A branch that learned what it is conditioned on fits the demos best under I = 1 and the failures under I = 0."""
    gen = torch.Generator().manual_seed(seed)
    sums: dict[str, float] = {}
    policy.eval()
    with torch.no_grad():
        for name, idx in groups.items():
            if not len(idx):
                continue
            idx = idx[torch.randperm(len(idx), generator=gen)[:n]]
            td = windows.__getitems__(idx.tolist())
            shape = td[keys.ACTION_CHUNK].shape  # [B, H, 20]
            for _ in range(draws):
                eps, tau = torch.randn(shape, generator=gen), torch.rand(shape[0], generator=gen)
                for ind in (1, 0, 2):
                    per = policy.sample_loss(td, indicator=ind, eps=eps, tau=tau)
                    key = f"{name}/I={'null' if ind == 2 else ind}"
                    sums[key] = sums.get(key, 0.0) + float(per.mean()) / draws
    return sums


def rollout_frames(all_set, stride: int) -> torch.Tensor:
    """``iteration.stride_frames`` of the iteration's rollouts (every episode that is not a demo, successful or
    not): the states of ``--oracle-episodes rollouts`` (full DAgger)."""
    from dgacrl.improve.iteration import stride_frames

    return stride_frames(all_set, stride, torch.tensor([m.get("source") != "demo" for m in all_set.metas]))


def offset_chunks(chunks: torch.Tensor, metres: float, seed: int = 0) -> torch.Tensor:
    """``--oracle-offset``: chunks ``[B, H, 20]`` with every hand's commanded positions moved by ``metres`` in a random
    direction per chunk (``frame.translate_window``, both hand slots); rotations and closures kept."""
    from tensordict import TensorDict

    from dgacrl.dgac.frame import translate_window

    d = torch.randn(chunks.shape[0], 3, generator=torch.Generator().manual_seed(seed))
    d = metres * d / d.norm(dim=-1, keepdim=True)
    moved = translate_window(TensorDict({keys.ACTION_CHUNK: chunks}, batch_size=[chunks.shape[0]]), d)
    return moved[keys.ACTION_CHUNK]


def nearest_reference_chunks(cfg, models, all_set, states, expert, frame: str = "object") -> torch.Tensor:
    """``--oracle reference``: for failed states ``states [B]`` with the expert's chunks ``expert [B, H, 20]``, the
    chunk of the successful frame of ``all_set`` whose chunk, moved onto the state (``DGACTransform.reference_chunk`` in
    ``frame``, a ``dgac.reference_frame``), is nearest the expert's in position, rotation and closure
    (``oracle.chunk_pose_distance``) -> ``[B, H, 20]``."""
    from dgacrl.dgac import DGACConfig, DGACTransform
    from dgacrl.geometry import HAND_DIM, pose_distance
    from dgacrl.improve.oracle import chunk_distance, chunk_pose_distance, nearest_reference

    bank = torch.nonzero(all_set.ep_success[all_set.frame_episode]).squeeze(-1)
    tr = DGACTransform(models["policy"], models["dynamics"], models["value"], DGACConfig.from_schema(
        cfg.dgac, seed=cfg.seed, reference_frame=frame, candidate_source="references",
    )).set_reference(all_set.__getitems__(bank))
    td, m = all_set.__getitems__(states), len(bank)
    out = tr.reference_chunk(td, nearest_reference(tr, td, expert, chunk_pose_distance))

    angle = pose_distance(out[..., :HAND_DIM], expert[..., :HAND_DIM])[1].mean()
    print(f"reference oracle: the nearest moved chunk is {100 * float(chunk_distance(out, expert).mean()):.1f} cm and "
          f"{float(angle.rad2deg()):.1f} deg from the expert's on average ({frame} frame, bank {m} frames)", flush=True)
    return out


def main(argv=None) -> int:
    from dgacrl.data.windows import EpisodeWindows, LabeledWindows
    from dgacrl.improve.iteration import (crossfit_values, dgac_inputs, extraction_labels, failed_frames,
                                          repair_failed_states)
    from dgacrl.eval.probe import load_iteration
    from dgacrl.improve.loop import read_run, start_bundle
    from dgacrl.improve.methods import extraction_steps, get_method
    from dgacrl.improve.oracle import chunk_distance, expert_corrections
    from dgacrl.improve.policy_update import extraction_indicator, extraction_sampling, mixture_weights, train_policy
    from dgacrl.improve.rollouts import make_policy, record
    from dgacrl.models.contrast import ContrastPolicy
    from dgacrl.improve.run_setup import rollout_env, run_env, task_instruction
    from dgacrl.seeds import ROLLOUT_SEEDS, SEED_STRIDE, TUNE_SEED_BASE
    from dgacrl.train.bundle import load_bundle

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--iteration", type=int, default=1)
    ap.add_argument("--variants", default="start,filtered,paper,outcome")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes per policy (tuning seeds)")
    ap.add_argument("--first-seed", type=int, default=TUNE_SEED_BASE)
    ap.add_argument("--guidance", default=None, help="CFG weights the CFGRL variants are evaluated at (default: "
                                                     "the run's cfg.guidance)")
    ap.add_argument("--steps", type=int, default=None, help="extraction budget (default: the run's)")
    ap.add_argument("--seed", type=int, default=None, help="training seed (default: the run's)")
    ap.add_argument("--demo-fraction", type=float, default=None, help="demo_fraction of the extractions")
    ap.add_argument("--repair-fraction", type=float, default=None, help="repair_fraction of the extractions")
    ap.add_argument("--policy-set", action="append", default=[],
                    help="PolicyConfig overrides of the re-extracted policies, key=value (e.g. indicator_in_time=true)")
    ap.add_argument("--cfgrl-set", action="append", default=[],
                    help="CFGRLSchema overrides of the CFGRL variants, key=value (e.g. negative=unconditional)")
    ap.add_argument("--trainer-set", action="append", default=[],
                    help="TrainerSchema overrides of the extractions, key=value (e.g. ema_decay=0.999)")
    ap.add_argument("--repair", default=None, help="redo the iteration's DGAC with this dgac.scorer")
    ap.add_argument("--set", action="append", default=[], help="dgac.* overrides for --repair, key=value")
    ap.add_argument("--repair-method", default="dgac",
                    help="the method whose selection redoes DGAC (dgac, or an ablation v2-v5: v2 copies the retrieved "
                         "reference's chunk)")
    ap.add_argument("--oracle", default=None, choices=("expert", "expert-recovered", "reference", "planner"),
                    help="replace the repairs by the scripted expert's chunk at the same failed states (the DAgger "
                         "ceiling of DGAC's relabeling, improve/oracle.py); expert-recovered keeps only the states "
                         "from which the expert still succeeds within the episode's budget; reference: the chunk of "
                         "the successful frame whose chunk, moved onto the failed state (--oracle-frame), is "
                         "nearest the expert's (resume=state) in position, rotation and closure: the best "
                         "correction the reference bank holds; planner: no expert, the adaptation controller's "
                         "pre-contact motion to the afforded contact of the instruction (oracle.PlannedCorrection)"),
    ap.add_argument("--oracle-resume", default="subgoal", choices=("subgoal", "state"),
                    help="where the oracle's expert resumes: the subgoal's first phase, or the phase the demos are "
                         "in at such a state (improve/oracle.resume_expert)")
    ap.add_argument("--planner-set", action="append", default=[],
                    help="KEY=VALUE settings of the planner's motion (PreContactConfig of improve/precontact.py) for "
                         "--oracle planner, e.g. clearance=0.001 (no rise to a safe height: straight to the hover "
                         "above the contact) yaw_tol=1.0")
    ap.add_argument("--oracle-frame", default="object", choices=("object", "failed"),
                    help="the frame --oracle reference moves the bank's chunks into (dgac.reference_frame)")
    ap.add_argument("--oracle-offset", type=float, default=0.0,
                    help="move the oracle's chunks by this many cm (a random direction per state, the same over the "
                         "chunk, both hands): how exact must a correction be to be worth the expert's?")
    ap.add_argument("--oracle-stride", type=int, default=None,
                    help="give the oracle's chunks to every K-th frame of the failed episodes (default: the states "
                         "DGAC processed, every repair_stride-th)")
    ap.add_argument("--oracle-episodes", default="failed", choices=("failed", "rollouts"),
                    help="whose frames the oracle relabels: the failed episodes' (DGAC's states), or every rollout's, "
                         "successful ones too (full DAgger on the iteration's rollouts; the demos keep their chunks)")
    ap.add_argument("--before", "--oracle-before", dest="before", type=int, default=None,
                    help="relabel only the failed states before this step of their episode (the oracle's, or "
                         "--repair's: DGAC is then redone on those states alone)")
    ap.add_argument("--compare-oracle", action="store_true",
                    help="also report how far the repaired chunks are from the expert's (resume=state) at the same "
                         "states, against the failing chunks' distance (improve/oracle.chunk_distance)")
    ap.add_argument("--branch-losses", action="store_true",
                    help="also report each re-extracted policy's flow-matching loss on demo / own-success / failed "
                         "windows under I = 1, 0, null (branch_losses)")
    ap.add_argument("--extra-rollouts", type=int, default=0,
                    help="add this many rollouts of the iteration's policy (next training seeds) to its data, in memory")
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args(argv)
    if not logging.getLogger().handlers:  # the package's progress lines ([improve] ...) on the console
        logging.basicConfig(level=logging.INFO, format="%(message)s")
    torch.set_num_threads(1)
    variants = parse_variants(args.variants)
    if args.oracle == "reference" and args.oracle_resume != "state":
        raise SystemExit("--oracle reference compares with the expert resumed as the demos would be: "
                         "add --oracle-resume state.")
    if args.oracle_offset and args.oracle is None:
        raise SystemExit("--oracle-offset moves the oracle's chunks: add --oracle expert (or reference).")
    policy_overrides = parse_assignments(args.policy_set)
    planner_motion = parse_assignments(args.planner_set)  # PreContactConfig settings of --oracle planner
    if planner_motion:
        from dataclasses import fields

        from dgacrl.improve.precontact import PreContactConfig

        if args.oracle != "planner":
            raise SystemExit("--planner-set sets the planner's motion: add --oracle planner.")
        known = {f.name for f in fields(PreContactConfig)}
        unknown = sorted(set(planner_motion) - known)
        if unknown:
            raise SystemExit(f"--planner-set {unknown}: not PreContactConfig settings; choose from {sorted(known)}.")
    if args.first_seed + args.episodes > TUNE_SEED_BASE + 10_000 or args.first_seed < TUNE_SEED_BASE:
        raise SystemExit(f"--first-seed must keep the episodes in the tuning range {TUNE_SEED_BASE}..+10000.")

    run, k = Path(args.run), args.iteration
    cfg = read_run(run)[0]  # the run's profile, policy_init, value_folds, trainer, ... as it recorded them
    cfg = replace(cfg, seed=cfg.seed if args.seed is None else args.seed,
                  demo_fraction=args.demo_fraction, repair_fraction=args.repair_fraction,
                  trainer=replace(cfg.trainer, **parse_assignments(args.trainer_set)),
                  cfgrl=replace(cfg.cfgrl, **parse_assignments(args.cfgrl_set)))
    cfg.validate()
    labels_path = run / f"iter{k}" / "labels.pt"
    if not labels_path.is_file():
        raise SystemExit(f"{labels_path} is missing: iteration {k} of {run} has not reached its labels.")
    current = start_bundle(run, k)
    init = current if cfg.policy_init == "previous" else None
    if init is None:
        raise SystemExit(f"{run} extracts from the human-pretrained policy (policy_init={cfg.policy_init}); this tool "
                         "re-extracts from the previous stage (policy_init=previous) only.")
    cfg, models, info, guidance_start, succ, fail = load_iteration(run, k, cfg)
    window, vocab = info["window"], info["vocab"]
    scratch_dir = tempfile.TemporaryDirectory(prefix="extraction_study_")  # removed when the tool exits
    scratch = Path(scratch_dir.name)
    extra_stats = None
    if args.extra_rollouts:
        reads_repairs = [v for v in variants if v not in EPISODE_VARIANTS and not v.endswith("-norepair")]
        if reads_repairs and args.repair is None and not args.set and args.repair_method == "dgac":
            raise SystemExit(f"--extra-rollouts changes the iteration's windows, so the stored repairs of {reads_repairs} "
                             "no longer apply: use start, bc_demos, filtered, bc_all, contrast or LABEL-norepair "
                             "variants, or --repair.")
        if args.oracle is not None or args.compare_oracle:
            raise SystemExit("--extra-rollouts cannot be combined with --oracle / --compare-oracle (they read the "
                             "stored repairs' states).")
        first = cfg.seed * SEED_STRIDE + ROLLOUT_SEEDS + 1000 * k + cfg.profile.rollouts_per_iter
        extra, extra_stats = record(rollout_env(cfg, info),
                                    make_policy(models["policy"], info, task_instruction(cfg), guidance=guidance_start,
                                                execute=cfg.execute),
                                    list(range(first, first + args.extra_rollouts)), f"rollout_iter{k}",
                                    desc="extra rollouts", workers=1)
        succ = succ + [e for e in extra if e[1]["success"]]
        fail = fail + [e for e in extra if not e[1]["success"]]
        print(f"extra rollouts (seeds {first}..{first + args.extra_rollouts - 1}): {extra_stats.successes}/"
              f"{extra_stats.episodes} successful", flush=True)
    all_set = EpisodeWindows(succ + fail, replace(window, indicator=1), vocab)
    kind = torch.tensor([0 if m.get("source") == "demo" else 1 if m.get("success") else 2
                         for m in all_set.metas])[all_set.frame_episode]  # per window: demo / own success / failed
    groups = {g: torch.nonzero(kind == i).flatten() for i, g in enumerate(("demo", "own_success", "failed"))}
    relabels = torch.load(labels_path, weights_only=True)["relabels"]
    # the cross-fitted V judges DGAC's repairs and the CFGRL labels; plain-BC variants do not need it
    needs_values = args.repair is not None or bool(args.set) or args.repair_method != "dgac" or any(
        v not in (*EPISODE_VARIANTS, "bc_repair", "bc_failed") for v in variants)
    crossfit = (crossfit_values(cfg, current, models, all_set, scratch if args.extra_rollouts else run / f"iter{k}")
                if cfg.value_folds > 1 and needs_values else None)
    repair_stats = None
    if args.repair is not None or args.set or args.repair_method != "dgac":
        dgac = cfg.dgac
        for key, val in parse_assignments(args.set).items():
            if not key.startswith("dgac.") or not hasattr(dgac, key[5:]):
                raise SystemExit(f"--set {key}=...: only dgac.* settings (DGACSchema fields) can be set.")
            dgac = replace(dgac, **{key[5:]: val})
        if args.repair is not None:
            dgac = replace(dgac, scorer=args.repair)
        cfg = replace(cfg, dgac=dgac)
        cfg.validate()
        print(f"redoing DGAC ({args.repair_method}): {', '.join([f'dgac.scorer={dgac.scorer}'] + args.set)}",
              flush=True)
        dgac_models, dgac_crossfit = dgac_inputs(cfg, models, crossfit, run)  # the V of dgac.value
        states = failed_frames(all_set, cfg.profile.repair_stride)
        if args.before is not None:
            states = states[all_set.frame_step[states] < args.before]
        relabels, repair_stats = repair_failed_states(cfg, get_method(args.repair_method), dgac_models, all_set, None,
                                                      info, guidance_start, dgac_crossfit, failed=states)
        repair_stats["before"] = args.before
        print(f"DGAC: {repair_stats}", flush=True)
    def expert_at(states, **kwargs):  # improve/oracle.expert_corrections in a fresh env of the run
        env = run_env(cfg, info)
        try:
            return expert_corrections(env, all_set, states, **kwargs)
        finally:
            env.close()

    expert_chunks = None  # the expert's chunks (resumed as the demos would be) where the oracle asked for them
    if args.oracle is not None:
        if args.oracle_episodes == "rollouts":
            states = rollout_frames(all_set, args.oracle_stride or cfg.profile.repair_stride)
        else:
            states = relabels["index"] if args.oracle_stride is None else failed_frames(all_set, args.oracle_stride)
        controller = "planner" if args.oracle == "planner" else "expert"
        relabels, oracle_stats = expert_at(states, resume=args.oracle_resume, controller=controller,
                                           planner=planner_motion if controller == "planner" else None)
        if args.oracle_resume == "state" and controller == "expert":
            expert_chunks = relabels["action_chunk"]
        if args.oracle == "reference":
            relabels["action_chunk"] = nearest_reference_chunks(cfg, models, all_set, states,
                                                                relabels["action_chunk"], args.oracle_frame)
        if args.oracle == "expert-recovered":
            relabels["repaired"] = relabels["repaired"] & relabels["recovered"]
        if args.oracle_offset:
            relabels["action_chunk"] = offset_chunks(relabels["action_chunk"], args.oracle_offset / 100, cfg.seed)
        if args.before is not None:
            relabels["repaired"] = relabels["repaired"] & (all_set.frame_step[relabels["index"]] < args.before)
        repair_stats = {"oracle": args.oracle, "resume": args.oracle_resume if controller == "expert" else None,
                        "planner": planner_motion if controller == "planner" else None,
                        "episodes": args.oracle_episodes, "offset_cm": args.oracle_offset,
                        "before": args.before, "stride": args.oracle_stride, **oracle_stats.as_dict()}
        print(f"expert oracle: {repair_stats}", flush=True)
    oracle_distance = None
    if args.compare_oracle and len(relabels["index"]):
        # the expert resumed as the demos would be; the oracle's own chunks when it just made them that way
        expert = expert_chunks if expert_chunks is not None else \
            expert_at(relabels["index"], to_end=False, resume="state")[0]["action_chunk"]
        own = all_set.__getitems__(relabels["index"])[keys.ACTION_CHUNK]
        rep = relabels["repaired"]
        d_rep, d_own = chunk_distance(relabels["action_chunk"], expert), chunk_distance(own, expert)
        oracle_distance = {"repaired_states": int(rep.sum()),
                           "repair_to_expert_cm": 100 * float(d_rep[rep].mean()) if rep.any() else None,
                           "own_to_expert_cm": 100 * float(d_own[rep].mean()) if rep.any() else None,
                           "own_to_expert_all_cm": 100 * float(d_own.mean())}
        print(f"distance to the expert's chunk: {oracle_distance}", flush=True)
    steps = extraction_steps(cfg.profile) if args.steps is None else args.steps
    guidances = [cfg.guidance] if args.guidance is None else [float(g) for g in args.guidance.split(",")]
    n_rep = int(relabels["repaired"].sum()) if len(relabels["index"]) else 0
    print(f"{run} iteration {k}: {len(succ)} successful, {len(fail)} failed episodes, {len(all_set)} windows, "
          f"{n_rep} repaired; extraction {steps} steps from {current}; evaluation {args.episodes} episodes from "
          f"seed {args.first_seed}", flush=True)

    def evaluate(policy, guidance: float) -> dict:
        deployed = make_policy(policy, info, task_instruction(cfg), guidance=guidance, execute=cfg.execute)
        seeds = list(range(args.first_seed, args.first_seed + args.episodes))
        _, st = record(rollout_env(cfg, info), deployed, seeds, "tune", desc="eval", workers=1, frames=False)
        lo, hi = st.ci95
        return {"successes": st.successes, "episodes": st.episodes, "success_rate": st.success_rate,
                "ci95": [lo, hi], "invalid": st.invalid}

    def bc_windows(eps: list) -> LabeledWindows:  # plain BC on these episodes' windows (I = 1)
        base = EpisodeWindows(eps, replace(window, indicator=1), vocab)
        return LabeledWindows(base, torch.arange(len(base)), sampling_weight=extraction_sampling(cfg, base, None))

    def fit(train, objective: str):
        with tempfile.TemporaryDirectory() as tmp:  # a fresh fit each time (a kept directory would resume)
            return train_policy(cfg, init, train, Path(tmp), objective, steps, policy_overrides)

    demos = [e for e in succ if e[1].get("source") == "demo"]
    rows = []
    for name in variants:
        t0 = time.perf_counter()
        labels = losses = None
        if name == "start":
            policy, data = load_bundle(current)[0]["policy"], "—"
            evals = {guidance_start: evaluate(policy, guidance_start)}
        else:
            if name in ("bc_repair", "bc_failed"):
                demo = torch.tensor([m.get("source") == "demo" for m in all_set.metas])[all_set.frame_episode]
                use_repair = name == "bc_repair"
                chosen = relabels["repaired"] if use_repair else torch.ones(len(relabels["index"]), dtype=torch.bool)
                rep_idx = relabels["index"][chosen] if len(relabels["index"]) else torch.zeros(0, dtype=torch.long)
                idx = torch.cat([torch.nonzero(demo).flatten(), rep_idx])
                is_rep = torch.cat([torch.zeros(int(demo.sum()), dtype=torch.bool), torch.ones(len(rep_idx), dtype=torch.bool)])
                chunk = torch.zeros(len(idx), window.chunk, 20)
                if len(rep_idx) and use_repair:
                    chunk[is_rep] = relabels["action_chunk"][chosen]
                train = LabeledWindows(all_set, idx, action_chunk=chunk, relabeled=is_rep & use_repair,
                                       sampling_weight=mixture_weights({"demo": ~is_rep, "repair": is_rep},
                                                                       {"demo": cfg.demo_fraction,
                                                                        "repair": cfg.repair_fraction}))
                objective = "bc"
                data = f"{int(demo.sum())} demo + {len(rep_idx)} {'repaired' if use_repair else 'failed'} windows"
                gs = [1.0]
            elif name in ("bc_demos", "filtered", "bc_all"):
                eps = {"bc_demos": demos, "filtered": succ, "bc_all": succ + fail}[name]
                train = bc_windows(eps)
                objective, data = "bc", f"{len(eps)} episodes, {len(train)} windows"
                gs = [1.0]
            elif name == "contrast":
                train, negative = bc_windows(demos), bc_windows(succ + fail)
                objective, data = "bc", f"{len(demos)} demos vs {len(succ) + len(fail)} episodes"
                gs = guidances
            else:
                label = name.removesuffix("-norepair")
                rel = relabels if not name.endswith("-norepair") else {"index": torch.zeros(0, dtype=torch.long),
                                                                        "repaired": torch.zeros(0, dtype=torch.bool)}
                labels = extraction_labels(replace(cfg, cfgrl=replace(cfg.cfgrl, label=label)),
                                           get_method("dgac"), models, all_set, rel, crossfit)
                N = len(all_set)
                chunk = relabeled = None
                if len(rel["index"]):
                    chunk, relabeled = torch.zeros(N, window.chunk, 20), torch.zeros(N, dtype=torch.bool)
                    chunk[rel["index"]] = rel["action_chunk"]
                    relabeled[rel["index"]] = rel["repaired"]
                train = LabeledWindows(all_set, torch.arange(N), indicator=extraction_indicator(cfg, labels.indicator),
                                       action_chunk=chunk,
                                       relabeled=relabeled,
                                       sampling_weight=extraction_sampling(cfg, all_set, relabeled))
                objective = "cfgrl"
                data = f"{N} windows, {int(labels.indicator.sum())} with I = 1"
                gs = guidances
            policy = fit(train, objective)
            if name == "contrast":
                policy = ContrastPolicy(policy, fit(negative, "bc"))
            if args.branch_losses and name != "contrast":
                losses = branch_losses(policy, all_set, groups)
                print(f"{name}: flow-matching loss by window group and indicator: "
                      + ", ".join(f"{k} {v:.4f}" for k, v in losses.items()), flush=True)
            evals = {g: evaluate(policy, g) for g in gs}
        for g, ev in evals.items():
            row = {"variant": name, "guidance": g, "data": data, **ev, "seconds": time.perf_counter() - t0}
            if labels is not None and labels.stats is not None:
                st = labels.stats.as_dict()
                row["i1_from"] = [st["positive_from_success"], st["positive_from_fail"], st["positive_from_repair"]]
                row["demo_positive"] = st["demo_positive"]
            if losses is not None:
                row["branch_losses"] = losses
            rows.append(row)
            lo, hi = ev["ci95"]
            print(f"| {name} | {g} | {data} | {ev['successes']}/{ev['episodes']} = {ev['success_rate']:.0%} "
                  f"[{lo:.0%}, {hi:.0%}] |", flush=True)
        if args.json:
            Path(args.json).write_text(json.dumps({"run": str(run), "iteration": k, "steps": steps,
                                                   "first_seed": args.first_seed, "repair": repair_stats,
                                                   "repair_method": args.repair_method, "oracle": args.oracle,
                                                   "oracle_distance": oracle_distance,
                                                   "dgac_overrides": args.set, "policy_overrides": policy_overrides,
                                                   "trainer_overrides": args.trainer_set,
                                                   "cfgrl_overrides": args.cfgrl_set,
                                                   "extra_rollouts": None if extra_stats is None else
                                                   {"episodes": extra_stats.episodes,
                                                    "successes": extra_stats.successes},
                                                   "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
