"""Does a value model rank the candidates of one state? Score value models on a probe dump, in seconds.

The counterfactual probe (``dgacrl probe ... dump=FILE``) executes K chunks from each held-out state and
lets the policy continue; its dump keeps, per candidate, V's inputs for the state the chunk really reached
and for f's prediction of it, and whether the episode then succeeded. This tool re-trains the value model
of a run's iteration in several ways and scores each on that dump without simulating again:

- ``pair V(real)``: within-state pairs whose outcomes differ, the share in which the higher V of the really
  reached state is the successful candidate (the probe's ``pair_accuracy.v_of_real``);
- ``pair V(f)``: the same with V of f's prediction (``v_of_f``; f as in the dump), also per class of pair
  (``eval.probe.pair_classes``: a closure flip in the pair, two of DGAC's candidates, other);
- ``AUC``: V(real) against success over all candidates of all states (across-state discrimination).

The value models are fine-tuned from the V the iteration started from (``--init``) on the run's episodes of
iterations <= k (the data the loop's V had), optionally with the robot adaptation episodes of the cache
(``--adaptation DIR``), for each budget of ``--steps``; ``--td`` is the TD weight (paper 10), ``--set``
overrides ``ValueConfig`` fields (a changed architecture starts from the pretrained weights where shapes
agree). Row ``dump`` is the V the probe itself used. ``--feature-baseline`` adds a plain MLP (64 hidden units, 800
full-batch AdamW steps, success of the episode as a logistic target) on hand-relative features of the current
frame (each hand's position minus every token position and point-group centroid, the closures), trained on the
same episodes: what V's inputs allow with that inductive bias, the analogue of f's per-object baseline. It is
also scored with f's predicted objects and the real wrist, and the reverse (which part of f's prediction
costs the ranking). ``--kinematic`` scores, instead of f's prediction, the *kinematic* one no dynamics model is
needed for: the objects as they are at t (copy-last) and the hands where the chunk commands them (its last
command ``a_{t+H-2}`` with its closures), by the iteration's V and by the feature MLP: is f worth more than that?
(needs a dump with the current states, written since the probe keeps them).

    python tools/value_ranking.py RUN --iteration 1 --dump PD.pt --steps 100,1000,3000 [--td 10] \
        [--adaptation CACHE/adapt_*/episodes] [--set gamma=0.99] [--init bc|fv]
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from torch import nn

from dgacrl import keys
from dgacrl.config import parse_assignments
from dgacrl.data.episode import list_episodes, load_episode
from dgacrl.data.windows import EpisodeWindows
from dgacrl.dgac.candidates import predicted_wrist, reached_command
from dgacrl.eval.probe import PAIR_CLASSES, load_dump, load_iteration
from dgacrl.eval.ranking import Outcomes, figures, fit_feature_mlp, score
from dgacrl.world_state import effector_hands, effector_point_count, effector_points, effector_tokens, is_effector
from dgacrl.train.bundle import load_bundle


def feature_baseline_rows(scored, outcomes: Outcomes) -> list:
    """The ``--feature-baseline`` rows of ``fit_feature_mlp``'s ``scored``."""
    return [("feature MLP (hand-relative, current frame)",
             figures(scored("reached", "reached"), scored("predicted", "predicted"), outcomes)),
            ("  same, f's objects + real wrist / real objects + f's wrist",
             figures(scored("predicted", "reached"), scored("reached", "predicted"), outcomes))]


def kinematic_state(current: dict, chunks: torch.Tensor) -> dict:
    """The prediction without f for ``K`` candidates: ``current`` (V's inputs at t, ``[K, ...]``) with the hands
    moved to the chunks' last command ``a_{t+H-2}`` (``chunks [K, H, 20]``, poses and closures) in the wrist
    state, the effector tokens and the effector points' current frame; the objects stay where they are."""
    cmd = reached_command(chunks).float()
    tokens, points = current[keys.TOKENS].clone(), current[keys.POINTS].clone()
    hands = effector_hands(tokens[0])
    if hands:
        tokens[:, is_effector(tokens[0])] = torch.as_tensor(effector_tokens(cmd.numpy(), hands))
        n = effector_point_count(tokens[0])
        for i, c in enumerate(cmd.numpy()):
            points[i, -n:, -1] = torch.as_tensor(effector_points(c, hands), dtype=points.dtype)
    return {**current, keys.TOKENS: tokens, keys.POINTS: points, keys.WRIST: cmd}


def with_kinematic(records: list[dict]) -> list[dict]:
    """Each record with a ``"kinematic"`` state (``kinematic_state``) -> the rows of ``--kinematic``."""
    if "current" not in records[0] or "chunks" not in records[0]:
        raise SystemExit("--kinematic needs a dump with the current states and the chunks (re-run dgacrl probe ... "
                         "dump=FILE with this version).")
    return [{**r, "kinematic": kinematic_state(r["current"], r["chunks"])} for r in records]


def kinematic_rows(value: nn.Module, records: list[dict], outcomes: Outcomes, mlp_scored=None) -> list:
    """The ``--kinematic`` rows: the iteration's V (and the feature MLP, ``mlp_scored(objects, wrist)``) on the
    kinematic prediction in the V(f) column."""
    real = score(value, records, "reached")
    rows = [("iteration's V on the kinematic prediction (objects at t, the commanded hands; no f)",
             figures(real, score(value, records, "kinematic"), outcomes))]
    if mlp_scored is not None:
        rows.append(("feature MLP on the kinematic prediction", figures(mlp_scored("reached", "reached"),
                                                                        mlp_scored("kinematic", "kinematic"), outcomes)))
    return rows


def wrist_variants(value: nn.Module, records: list[dict], outcomes: Outcomes) -> list:
    """The ``--wrist-variants`` rows: V of f's predicted states with the wrist's pose from the chunk
    (``predicted_wrist(pose="command")``, needs the dump's chunks) and with the really reached wrist."""
    if "chunks" not in records[0]:
        raise SystemExit("--wrist-variants needs a dump with the candidates' chunks (re-run dgacrl probe ... dump=FILE).")

    def with_wrist(fn):
        return [{**r, "predicted": {**r["predicted"], keys.WRIST: fn(r)}} for r in records]

    def command(r):  # DGAC's own predicted_wrist(pose="command") on the dumped prediction
        state = {keys.TOKENS: r["reached"][keys.TOKENS][:1]}
        return predicted_wrist(state, r["predicted"][keys.TOKENS][None], r["chunks"][None], "command")[0]

    real = score(value, records, "reached")
    return [("iteration's V on f's objects, wrist pose from a_{t+H-2} + f's closure",
             figures(real, score(value, with_wrist(command), "predicted"), outcomes)),
            ("iteration's V on f's objects, the real wrist",
             figures(real, score(value, with_wrist(lambda r: r["reached"][keys.WRIST]), "predicted"), outcomes))]


def train_value(init_models, models, train, overrides: dict, steps: int, td: float, tcfg, seed: int) -> nn.Module:
    """A copy of the initial V (with ``overrides`` applied; weights kept where shapes agree) fine-tuned ``steps``
    on ``train`` (MSE + ``td`` x TD), seeded by ``seed``."""
    from dgacrl.train.fit import fit_one

    value = copy.deepcopy(init_models["value"])
    if overrides:
        fresh = type(value)(replace(value.cfg, **overrides))
        state = {k: v for k, v in value.state_dict().items()
                 if k in fresh.state_dict() and fresh.state_dict()[k].shape == v.shape}
        fresh.load_state_dict(state, strict=False)
        value = fresh
        idx = torch.randperm(len(train), generator=torch.Generator().manual_seed(seed))[:2048]
        value.fit_relative(train.__getitems__(idx))
    with tempfile.TemporaryDirectory() as tmp:
        return fit_one(models, "value", value, train, steps, tmp, tcfg, td=td, seed=seed, resume=False)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--iteration", type=int, default=1)
    ap.add_argument("--dump", required=True, help="dgacrl probe ... dump=FILE of the same run and iteration")
    ap.add_argument("--steps", default="100,1000", help="fine-tuning budgets, comma-separated")
    ap.add_argument("--td", type=float, default=10.0, help="TD weight of the fine-tuning (paper 10)")
    ap.add_argument("--init", choices=("bc", "fv"), default="bc",
                    help="start from the V the iteration started from (bc: the previous stage's bundle) or "
                         "from the iteration's fine-tuned V (fv)")
    ap.add_argument("--adaptation", default=None, help="also train on these robot episodes (a directory)")
    ap.add_argument("--set", action="append", default=[], help="ValueConfig overrides, key=value,...")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ensemble", type=int, default=1,
                    help="train this many value models (seeds seed, seed+1, ...) per budget and average their scores")
    ap.add_argument("--feature-baseline", action="store_true", help="also the hand-relative feature MLP")
    ap.add_argument("--kinematic", action="store_true",
                    help="also V (and the MLP) on the prediction without f: objects at t, the commanded hands")
    ap.add_argument("--wrist-variants", action="store_true",
                    help="also the iteration's V on f's predicted objects with other wrists (the command's pose "
                         "with f's closure, dgac.wrist_pose=command; the real wrist)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)

    dump = load_dump(args.dump)
    records = dump["records"]
    outcomes = Outcomes.of(records)
    rows = [("dump (the probe's V)", figures(np.stack([r["v_of_real"].numpy() for r in records]),
                                              np.stack([r["v_of_f"].numpy() for r in records]), outcomes))]

    from dgacrl.improve.loop import start_bundle
    from dgacrl.improve.run_setup import trainer_settings

    run = Path(args.run)
    cfg, models, info, _, succ, fail = load_iteration(run, args.iteration)
    start = start_bundle(run, args.iteration)
    init_models = load_bundle(start)[0] if args.init == "bc" else models
    episodes = succ + fail
    if args.adaptation:
        episodes += [load_episode(p) for p in list_episodes(args.adaptation)]
    window, vocab = replace(info["window"], indicator=1), info["vocab"]
    train = EpisodeWindows(episodes, window, vocab)
    n_s = sum(bool(m["success"]) for _, m in episodes)
    print(f"training data: {len(episodes)} episodes ({n_s} successful), {len(train)} windows; init {start if args.init == 'bc' else 'fv'}")
    rows.append((f"init ({args.init}), no fine-tuning", figures(score(init_models["value"], records, "reached"),
                                                                 score(init_models["value"], records, "predicted"),
                                                                 outcomes)))
    overrides = parse_assignments([kv for group in args.set for kv in group.split(",")])
    if args.wrist_variants:
        rows += wrist_variants(models["value"], records, outcomes)
    if args.kinematic:
        records = with_kinematic(records)
    mlp = fit_feature_mlp(train, records, args.seed) if args.feature_baseline else None
    if mlp is not None:
        rows += feature_baseline_rows(mlp, outcomes)
    if args.kinematic:
        rows += kinematic_rows(models["value"], records, outcomes, mlp)
    tcfg = trainer_settings(cfg)
    for steps in (int(s) for s in args.steps.split(",") if s.strip()):
        t0 = time.perf_counter()
        real, pred = [], []
        for seed in range(args.seed, args.seed + args.ensemble):
            value = train_value(init_models, models, train, overrides, steps, args.td, tcfg, seed)
            real.append(score(value, records, "reached"))
            pred.append(score(value, records, "predicted"))
        fig = figures(np.mean(real, 0), np.mean(pred, 0), outcomes)
        rows.append((f"{steps} steps, td {args.td:g}" + (f", {overrides}" if overrides else "")
                     + (f", mean of {args.ensemble} seeds" if args.ensemble > 1 else ""), fig))
        print(f"  {rows[-1][0]}: pair V(real) {100 * fig['pair_v_real']:.1f}%, V(f) {100 * fig['pair_v_f']:.1f}%, "
              f"AUC {fig['auc_v_real']:.3f}; {time.perf_counter() - t0:.0f} s", flush=True)

    print(f"\n{len(records)} states, {rows[0][1]['pairs']} pairs (dump {args.dump})")
    counts = rows[0][1]  # "pairs_CLASS": the same for every row (the dump's outcomes)
    print("| value model | pair V(real) | pair V(f) | " + " | ".join(f"V(f), {c} ({counts[f'pairs_{c}']})"
                                                                     for c in PAIR_CLASSES)
          + " | AUC V(real) | DGAC's pick by V(f): success / random / perfect |\n|---|---|---|"
          + "---|" * len(PAIR_CLASSES) + "---|---|")
    for name, fig in rows:
        print(f"| {name} | {100 * fig['pair_v_real']:.1f}% | {100 * fig['pair_v_f']:.1f}% | "
              + " | ".join(f"{100 * fig[f'pair_v_f_{c}']:.1f}%" for c in PAIR_CLASSES) + f" | {fig['auc_v_real']:.3f} | "
              f"{100 * fig['picked_success']:.1f}% / {100 * fig['random_success']:.1f}% / {100 * fig['best_success']:.1f}% |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
