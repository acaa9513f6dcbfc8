"""Does a dynamics model let V rank the candidates of one state? Re-train f, re-predict a probe dump, in minutes.

The counterfactual probe (``dgacrl probe ... dump=FILE``) keeps, per held-out state, the state at t, the K
candidate chunks, the states they really reached and whether the episode then succeeded. This tool fine-tunes
the iteration's f (the one DGAC used, ``iterK/fv.pt``) on the run's episodes of iterations <= k, optionally
with more episodes (``--data DIR``: e.g. the cache's adaptation episodes, or a human corpus recorded with other
``variability.*``), predicts every candidate again (DGAC's one-step prediction, one dynamics noise per state
shared by its candidates) and prints, against the same outcomes:

- ``pair V(f)``: the within-state pair accuracy of the iteration's V on the new predictions (all pairs and per
  class of ``eval.probe.pair_classes``: a closure flip in the pair, two of DGAC's candidates, other);
- ``pair MLP(f)``: the same with the hand-relative feature MLP (``eval.ranking.fit_feature_mlp``, as
  ``tools/value_ranking.py --feature-baseline``: what the predictions allow with that inductive bias);
- the error of the predicted closure (effector token) against the really reached one, for the closure-flip
  candidates and for the others, and the height error of the objects for the closure flips (does f know
  that an opened hand lets go?); and the same closure error of a least-squares line on the closure at t and
  the chunk's commanded closures, fitted on f's training windows (``closure_baseline``): what f could know.

Row ``dump`` is f as the probe had it; ``--steps 0`` re-predicts with the iteration's f unchanged (a control
for the noise draw). ``--out FILE`` writes the dump with the new predictions, for ``tools/value_ranking.py``.

    python tools/dynamics_ranking.py RUN --iteration 1 --dump PD.pt --steps 0,1000 [--data DIR ...] [--lr 1e-4]
        [--set visual_weight=100] [--seed 0] [--out PD_new.pt]
"""

from __future__ import annotations

import argparse
import copy
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict
from torch import nn

from dgacrl import keys
from dgacrl.data.episode import list_episodes, load_episode
from dgacrl.data.windows import EpisodeWindows
from dgacrl.dgac import candidates as C
from dgacrl.eval.probe import PAIR_CLASSES, load_dump, load_iteration, pair_accuracy
from dgacrl.eval.ranking import Outcomes, fit_feature_mlp, pair_figures, score
from dgacrl.geometry import CLOSURE
from dgacrl.world_state import TOKEN_ARTICULATION, is_effector


#: DynamicsConfig fields ``--set`` may change: they act in the loss only, so the trained weights still fit
TRAINING_FIELDS = ("visual_weight", "tau_zero_prob", "tau_dist")


def fine_tune(models: dict, train: EpisodeWindows, steps: int, tcfg, seed: int, overrides: dict | None = None
              ) -> nn.Module:
    """A copy of ``models["dynamics"]`` trained ``steps`` more on ``train`` (dynamics loss only), with the
    ``TRAINING_FIELDS`` of ``overrides`` applied to its config."""
    from dgacrl.train.fit import fit_one

    f = copy.deepcopy(models["dynamics"])
    if overrides:
        f.cfg = replace(f.cfg, **overrides)
    if steps:
        with tempfile.TemporaryDirectory() as tmp:
            fit_one(models, "dynamics", f, train, steps, tmp, tcfg, seed=seed, resume=False)
    return f.eval()


@torch.no_grad()
def predict(f: nn.Module, records: list[dict], steps: int, wrist_pose: str, seed: int) -> list[dict]:
    """V's inputs of f's prediction of every candidate of every record (``records[i]["predicted"]``'s layout);
    the dynamics noise of record ``i`` is drawn from ``seed + i`` and shared by its candidates."""
    out = []
    for i, r in enumerate(records):
        td = TensorDict({k: v[:1] for k, v in r["current"].items()}, batch_size=[1])
        cand = r["chunks"][None].float()
        noise = C.draw_noise(torch.Generator().manual_seed(seed + i), 1, cand.shape[1], tuple(cand.shape[2:]),
                             (f.Lz, f.D), (f.Lp, f.Hp))
        z_hat, p_hat = f.predict(td, cand, steps=steps, noise=(noise.eps_z, noise.eps_p))
        out.append({**r["predicted"], keys.TOKENS: z_hat[0].float(), keys.POINTS: p_hat[0].float(),
                    keys.WRIST: C.predicted_wrist(td, z_hat.float(), cand, wrist_pose)[0]})
    return out


def gripper_errors(records: list[dict], which: str = "predicted") -> dict[str, float]:
    """Mean |predicted - reached| closure (hand 0) of the closure-flip candidates and of the others, and the
    mean |height error| (m) of the object tokens for the closure flips."""
    flip, other, height = [], [], []
    for r in records:
        obj = ~is_effector(r["current"][keys.TOKENS][0]) & r["current"][keys.TOKEN_MASK][0].bool()
        err = (r[which][keys.WRIST][:, CLOSURE] - r["reached"][keys.WRIST][:, CLOSURE]).abs()
        dz = (r[which][keys.TOKENS][:, obj, 2] - r["reached"][keys.TOKENS][:, obj, 2]).abs().mean(-1)
        for k, kind in enumerate(r["kinds"]):
            (flip if kind == "closure" else other).append(float(err[k]))
            if kind == "closure":
                height.append(float(dz[k]))
    mean = lambda x: float(np.mean(x)) if x else float("nan")  # noqa: E731
    return {"closure_error_flips": mean(flip), "closure_error_others": mean(other), "object_height_error_flips": mean(height)}


def _effector_closure(tokens: torch.Tensor) -> torch.Tensor:
    """``z [B, Lz, D] -> [B]``: the closure of the (first) effector token."""
    return tokens[:, int(is_effector(tokens[0]).nonzero()[0]), TOKEN_ARTICULATION]


def closure_baseline(train: EpisodeWindows, records: list[dict]) -> list[dict]:
    """``records`` with ``"predicted"``'s wrist closure replaced by a least-squares line on [closure at t, the
    chunk's H commanded closures (hand 0), 1], fitted on the effector token's closure at t+H-1 of ``train``."""
    td = train.__getitems__(torch.arange(len(train)))

    def design(tokens, chunks):
        return torch.cat([_effector_closure(tokens)[:, None], chunks[:, :, CLOSURE], torch.ones(len(chunks), 1)], 1)

    w = torch.linalg.lstsq(design(td[keys.TOKENS], td[keys.ACTION_CHUNK]),
                           _effector_closure(td[keys.FUTURE_TOKENS])[:, None]).solution
    out = []
    for r in records:
        wrist = r["predicted"][keys.WRIST].clone()
        wrist[:, CLOSURE] = (design(r["current"][keys.TOKENS], r["chunks"].float()) @ w)[:, 0].clamp(0.0, 1.0)
        out.append({**r, "predicted": {**r["predicted"], keys.WRIST: wrist}})
    return out


def row(value: nn.Module, mlp_scored, records: list[dict], outcomes: Outcomes) -> dict:
    """The figures of ``records``' ``"predicted"`` states (module docstring)."""
    fig = {**pair_figures(score(value, records, "predicted"), outcomes, "v_f"), **gripper_errors(records)}
    if mlp_scored is not None:
        fig["pair_mlp_f"] = pair_accuracy(mlp_scored("predicted", "predicted", records), outcomes.success).accuracy
    return fig


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--iteration", type=int, default=1)
    ap.add_argument("--dump", required=True, help="dgacrl probe ... dump=FILE of the same run and iteration")
    ap.add_argument("--steps", default="0,1000", help="fine-tuning budgets of f, comma-separated (0: unchanged)")
    ap.add_argument("--data", action="append", default=[], help="more episodes to train f on (a directory)")
    ap.add_argument("--lr", type=float, default=None, help="learning rate (default: the run's trainer lr)")
    ap.add_argument("--set", action="append", default=[],
                    help=f"DynamicsConfig overrides of the fine-tuning, key=value,... (one of {list(TRAINING_FIELDS)})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-feature-baseline", action="store_true", help="skip the feature MLP column")
    ap.add_argument("--out", default=None, help="write the dump with the last budget's predictions")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from dgacrl.config import parse_assignments
    from dgacrl.improve.run_setup import trainer_settings

    overrides = parse_assignments([kv for group in args.set for kv in group.split(",")])
    if set(overrides) - set(TRAINING_FIELDS):
        raise SystemExit(f"--set {sorted(set(overrides) - set(TRAINING_FIELDS))}: only {list(TRAINING_FIELDS)} can change "
                         "for a fine-tuning (the others change the architecture).")

    dump = load_dump(args.dump)
    records = dump["records"]
    if "current" not in records[0] or "chunks" not in records[0]:
        raise SystemExit(f"{args.dump} has no current states / chunks: re-run dgacrl probe ... dump=FILE with this "
                         "version.")
    outcomes = Outcomes.of(records)
    run = Path(args.run)
    cfg, models, info, _, succ, fail = load_iteration(run, args.iteration)
    episodes = succ + fail
    for d in args.data:
        found = [load_episode(p) for p in list_episodes(d)] if Path(d).is_dir() else []
        if not found:
            raise SystemExit(f"--data {d}: no episodes there (a directory of episode_* folders, e.g. "
                             "CACHE/adapt_*/episodes or a dgacrl record-human out=DIR).")
        episodes += found
    window, vocab = replace(info["window"], indicator=1), info["vocab"]
    train = EpisodeWindows(episodes, window, vocab)
    print(f"f trained on {len(episodes)} episodes, {len(train)} windows (run {run}, iteration {args.iteration}"
          + (f", + {args.data}" if args.data else "") + ")", flush=True)
    tcfg = trainer_settings(cfg)
    if args.lr is not None:
        tcfg = replace(tcfg, lr=args.lr)
    value = models["value"].eval()
    base = EpisodeWindows(succ + fail, window, vocab)  # the feature MLP learns from the run's own episodes
    mlp = None if args.no_feature_baseline else fit_feature_mlp(base, records, args.seed)
    rows = [("dump (f as the probe had it)", row(value, mlp, records, outcomes))]
    steps_f, pose = int(cfg.dgac.dynamics_steps), cfg.dgac.wrist_pose
    new = records
    for steps in (int(s) for s in args.steps.split(",") if s.strip()):
        f = fine_tune(models, train, steps, tcfg, args.seed, overrides)
        new = [{**r, "predicted": p} for r, p in zip(records, predict(f, records, steps_f, pose, args.seed), strict=True)]
        rows.append((f"f + {steps} steps" + (f" (+ {len(args.data)} data dirs)" if args.data and steps else "")
                     + (f", {overrides}" if overrides and steps else ""),
                     row(value, mlp, new, outcomes)))
    line = gripper_errors(closure_baseline(train, records))
    print(f"closure of a least-squares line on [closure at t, the chunk's closures] (f's training windows): error "
          f"{line['closure_error_flips']:.3f} on the closure flips, {line['closure_error_others']:.3f} on the others")
    if args.out:
        v_f = score(value, new, "predicted")
        torch.save({"settings": {**dump["settings"], "dynamics_ranking": {"data": args.data, "steps": args.steps,
                                                                          "lr": args.lr, "seed": args.seed}},
                    "records": [{**r, "v_of_f": torch.as_tensor(v)} for r, v in zip(new, v_f, strict=True)]}, args.out)
        print(f"wrote {args.out}")

    print(f"\n{len(records)} states, {outcomes.success.shape[1]} candidates each (dump {args.dump})")
    cols = ["pair V(f)"] + [f"V(f), {c}" for c in PAIR_CLASSES] + (["pair MLP(f)"] if mlp is not None else []) + \
        ["closure error: flips / others", "object height error, flips (cm)"]
    print("| f | " + " | ".join(cols) + " |\n|---|" + "---|" * len(cols))
    for name, fig in rows:
        cells = [f"{100 * fig['pair_v_f']:.1f}%"] + [f"{100 * fig[f'pair_v_f_{c}']:.1f}%" for c in PAIR_CLASSES]
        if mlp is not None:
            cells.append(f"{100 * fig['pair_mlp_f']:.1f}%")
        cells += [f"{fig['closure_error_flips']:.3f} / {fig['closure_error_others']:.3f}",
                  f"{100 * fig['object_height_error_flips']:.2f}"]
        print(f"| {name} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
