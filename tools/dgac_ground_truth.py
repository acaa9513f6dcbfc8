"""Ground truth for DGAC in simulation: do the candidates DGAC ranks highest actually do better?

The paper cannot check this on real robots; in MuJoCo we can restore a failed state and execute each
candidate. For a finished ``dgacrl improve`` run and one of its iterations k, this tool

1. loads the models of iteration k at the moment DGAC ran (``iterK/fv.pt``: the policy that collected the
   iteration's rollouts, f and V fine-tuned on all data) and D_succ of that iteration (the demos and the
   successful rollouts of iterations <= k) as DGAC's reference bank;
2. rolls that policy out on fresh seeds (``--seed``.., disjoint from training and evaluation seeds) and
   snapshots the simulator (``ManipulationEnv.snapshot``) at every ``repair_stride``-th step;
3. for states of failed episodes (all recoverable ones, plus up to ``--others`` not recoverable per episode),
   runs DGAC's retrieval and candidate generation (``DGACTransform.candidates``: N chunks, V(f(o, a)));
4. from each state executes, in the simulator, the chunk the policy played (``original``) and the candidates
   DGAC's selection rules pick (``max`` = ours, ``median``, ``min``, ``random``), then lets the same policy
   continue to the end of the episode with the same noise for every variant (common random numbers).

It prints and writes (``--out``) the realized success of each variant, paired wins of ``max`` against the
others, and how well the predicted value ranks the executed candidates (ROC-AUC of V(f(o, a)) for the
realized success). DGAC's settings are ``ImproveConfig``'s defaults (a run's ``stages.json`` does not record
them); ``--top-k``, ``--delta-s``, ``--delta-v`` override them. Usage::

    python tools/dgac_ground_truth.py RUN_DIR --iteration 1 --episodes 40 --out gt.json
"""

from __future__ import annotations

import argparse
import copy
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from dgacrl import keys
from dgacrl.data.windows import EpisodeWindows
from dgacrl.dgac import DGACTransform
from dgacrl.eval.pretrain_metrics import roc_auc
from dgacrl.eval.probe import (Episode, PolicyContinuation, Snapshot, bank_windows, dgac_config, episode_windows,
                               execute_chunk, load_iteration, pair_accuracy)
from dgacrl.eval.stats import wilson_interval
from dgacrl.improve.run_setup import run_env, task_instruction
from dgacrl.improve.rollouts import make_actor

VARIANTS = ("original", "max", "median", "min", "random")


@torch.no_grad()
def counterfactual(env, policy: PolicyContinuation, snapshot: Snapshot, chunk: np.ndarray, seed: int,
                   value=None) -> dict:
    """``execute_chunk`` (play ``chunk [H, 20]`` from ``snapshot``, then the policy to the episode's end) as a
    row: ``{"success", "subgoal"}`` (subgoal at the chunk's end), with ``value`` also ``"real_value"``: V of the
    state the chunk really reached (the policy's history after the chunk), and, privately, ``"_obs"``: the
    observation after the chunk."""
    out = execute_chunk(env, policy, snapshot, chunk, seed)
    real_value = None
    if value is not None:
        reached = copy.copy(policy.actor.history)
        reached.frames = list(snapshot.policy)
        for obs in [snapshot.obs, *out.frames]:
            reached.push(obs)
        real_value = float(value(reached.context()))
    return {"success": out.success, "subgoal": out.subgoal, "real_value": real_value, "_played": out.played,
            "_obs": out.frames[-1] if out.frames else snapshot.obs}


def evaluate_state(env, policy: PolicyContinuation, transform: DGACTransform, value, ep: Episode, step: int,
                   win, ref, rng: np.random.Generator) -> dict:
    """One failed state: DGAC's ``N`` candidates for window ``win [1]`` (reference ``ref [1]``), then the
    policy's own chunk and the max / median / min / random candidates executed from ``ep``'s snapshot at
    ``step`` (``counterfactual``, one continuation seed for all). ``{"step", "replay_exact", "variants"}``."""
    chunks, values, _ = transform.candidates(win, ref)
    chunks, values = chunks[0].numpy(), values[0].numpy()
    order = np.argsort(values)
    picks = {"original": None, "max": int(order[-1]), "median": int(order[len(order) // 2]),
             "min": int(order[0]), "random": int(rng.integers(len(values)))}
    row = {"step": step, "variants": {}}
    cseed = int(rng.integers(2**31))
    for name, j in picks.items():
        chunk = win[keys.ACTION_CHUNK][0].numpy() if j is None else chunks[j]
        out = counterfactual(env, policy, ep.snapshots[step], chunk, cseed, value)
        played, obs_end = out.pop("_played"), out.pop("_obs")
        if j is None:  # the policy's own chunk replays the recorded episode exactly (a self-check)
            t_end = min(step + played, len(ep.frames) - 1)
            row["replay_exact"] = all(np.array_equal(obs_end[k], ep.frames[t_end][k]) for k in obs_end)
        out["pred_value"] = None if j is None else float(values[j])
        row["variants"][name] = out
    return row


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a finished (or past iteration k's fine-tuning) dgacrl improve run")
    ap.add_argument("--iteration", type=int, default=1)
    ap.add_argument("--episodes", type=int, default=40, help="fresh rollouts of the iteration's policy")
    ap.add_argument("--seed", type=int, default=3_000_000, help="first rollout seed (disjoint from the run's)")
    ap.add_argument("--others", type=int, default=3, help="not-recoverable states per failed episode")
    ap.add_argument("--top-k", type=int, default=None, help="override dgac.top_k")
    ap.add_argument("--delta-s", type=float, default=None, help="override dgac.delta_s")
    ap.add_argument("--delta-v", type=float, default=None, help="override dgac.delta_v")
    ap.add_argument("--max-states", type=int, default=None, help="stop after evaluating this many states")
    ap.add_argument("--finetune-steps", type=int, default=0,
                    help="fine-tune f and V this many more steps on the iteration's data first (TD x10, as the "
                         "loop does; logs and checkpoints under --work): does a better-trained f/V rank better?")
    ap.add_argument("--work", type=Path, default=None, help="directory for --finetune-steps (default: next to --out)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=None, help="write the figures as JSON")
    ap.add_argument("--summarize", type=Path, default=None,
                    help="only print the figures of a JSON this tool wrote (its rows), running nothing")
    args = ap.parse_args(argv)
    if args.summarize is not None:
        saved = json.loads(args.summarize.read_text())
        summary = summarize(saved["rows"])
        print(json.dumps(summary, indent=1))
        return {**summary, "rows": saved["rows"]}
    torch.set_num_threads(args.threads)
    t_start = time.perf_counter()

    cfg, models, info, guidance, succ, fail = load_iteration(args.run, args.iteration)
    if args.finetune_steps > 0:
        from dgacrl.improve.iteration import finetune_dynamics_value

        work = args.work or (args.out.with_suffix("") if args.out else Path("dgac_ground_truth_finetune"))
        all_set = EpisodeWindows(succ + fail, replace(info["window"], indicator=1), info["vocab"])
        finetune_dynamics_value(cfg, models, info, all_set, work, args.finetune_steps)
    d = cfg.dgac
    dcfg = dgac_config(d, top_k=args.top_k or d.top_k, delta_v=d.delta_v if args.delta_v is None else args.delta_v,
                       delta_s=d.delta_s if args.delta_s is None else args.delta_s, seed=0)
    window, vocab = replace(info["window"], indicator=1), info["vocab"]
    transform = DGACTransform(models["policy"], models["dynamics"], models["value"], dcfg)
    transform.set_reference(bank_windows(succ, window, vocab, limit=None))
    stride = cfg.profile.repair_stride

    env = run_env(cfg, info)
    policy = PolicyContinuation(make_actor(models["policy"], info, task_instruction(cfg), guidance=guidance,
                                           seed=args.seed, execute=cfg.execute))
    rng = np.random.default_rng(args.seed)
    rows, n_fail, n_states, n_rec = [], 0, 0, 0
    for e in range(args.episodes):
        if args.max_states is not None and len(rows) >= args.max_states:
            break
        ep = Episode(env, policy, args.seed + e, stride)
        if ep.success or ep.invalid:
            continue
        n_fail += 1
        windows = episode_windows(ep, env, window, vocab, "ground_truth")
        steps = [t for t in sorted(ep.snapshots) if t < len(windows)]
        wins = windows.__getitems__(torch.tensor(steps))
        rel = transform(wins.clone())
        n_states += len(steps)
        rec = rel[keys.RECOVERABLE].numpy()
        n_rec += int(rec.sum())
        chosen = list(np.flatnonzero(rec))
        others = np.flatnonzero(~rec)
        chosen += list(rng.choice(others, size=min(args.others, len(others)), replace=False))
        for i in chosen:
            if args.max_states is not None and len(rows) >= args.max_states:
                break
            ref = rel[keys.RETRIEVED_INDEX][i : i + 1]
            if int(ref) < 0:
                continue
            row = evaluate_state(env, policy, transform, models["value"], ep, steps[i], wins[i : i + 1], ref, rng)
            row.update(episode=args.seed + e, recoverable=bool(rec[i]), similarity=float(rel[keys.SIMILARITY][i]))
            rows.append(row)
        print(f"episode {e}: failed, {len(steps)} states, {int(rec.sum())} recoverable; {len(rows)} evaluated so far",
              flush=True)
    env.close()
    summary = summarize(rows)
    summary.update({"run": str(args.run), "iteration": args.iteration, "episodes": args.episodes,
                    "finetune_steps": args.finetune_steps,
                    "failed_episodes": n_fail, "failed_states": n_states, "recoverable_states": n_rec,
                    "dgac": {"top_k": dcfg.top_k, "delta_s": dcfg.delta_s, "delta_v": dcfg.delta_v,
                             "n_candidates": dcfg.n_candidates}, "seconds": time.perf_counter() - t_start})
    print(json.dumps({k: v for k, v in summary.items() if k != "rows"}, indent=1))
    if args.out:
        args.out.write_text(json.dumps({**summary, "rows": rows}, indent=1))
    return {**summary, "rows": rows}


def within_state_ranking(rows: list[dict], key: str = "pred_value") -> dict:
    """Pairs of executed candidates of the same state with different realized outcomes: the fraction where
    the successful one has the higher ``key`` (0.5 = chance; ties count 1/2; ``eval.probe.pair_accuracy``).
    ``pred_value`` V(f(o, a)) is what ``max`` selection relies on; ``real_value`` (V of the state really
    reached) separates V's share from f's. Rows without ``key`` are skipped."""
    cands = [[r["variants"][v] for v in VARIANTS if v != "original"] for r in rows]
    cands = [c for c in cands if all(x.get(key) is not None for x in c)]
    score = np.array([[x[key] for x in c] for c in cands], float).reshape(len(cands), len(VARIANTS) - 1)
    success = np.array([[x["success"] for x in c] for c in cands], bool).reshape(score.shape)
    pairs, correct = pair_accuracy(score, success)
    return {"pairs": pairs, "correct": correct}


def real_value_figures(rows: list[dict]) -> dict:
    """With ``real_value`` recorded: success when picking, per state, the executed candidate whose really
    reached state has the best / worst V, and the correlation of V(f(o, a)) with that V across all executed
    candidates and (mean) among the candidates of one state."""
    cands = [[r["variants"][v] for v in VARIANTS if v != "original"] for r in rows]
    cands = [c for c in cands if all(x.get("real_value") is not None for x in c)]
    if not cands:
        return {}
    best = np.mean([max(c, key=lambda x: x["real_value"])["success"] for c in cands])
    worst = np.mean([min(c, key=lambda x: x["real_value"])["success"] for c in cands])
    pred = np.array([[x["pred_value"] for x in c] for c in cands])
    real = np.array([[x["real_value"] for x in c] for c in cands])
    within = [np.corrcoef(p, q)[0, 1] for p, q in zip(pred, real, strict=True) if p.std() > 0 and q.std() > 0]
    return {"best_real_value_pick": float(best), "worst_real_value_pick": float(worst),
            "pred_real_correlation": float(np.corrcoef(pred.ravel(), real.ravel())[0, 1]),
            "pred_real_correlation_within_state": float(np.mean(within)) if within else float("nan")}


def summarize(rows: list[dict]) -> dict:
    """Success per variant (all evaluated states and the recoverable subset), paired max-vs-X wins/losses,
    ROC-AUC of V(f(o, a)) for the realized success over the executed candidates."""
    out = {}
    for subset, sel in (("all", rows), ("recoverable", [r for r in rows if r["recoverable"]])):
        block = {"states": len(sel), "replay_exact": sum(r.get("replay_exact", False) for r in sel)}
        for v in VARIANTS:
            s = sum(r["variants"][v]["success"] for r in sel)
            lo, hi = wilson_interval(s, len(sel)) if sel else (float("nan"), float("nan"))
            block[v] = {"success_rate": s / len(sel) if sel else float("nan"), "ci95": [lo, hi],
                        "mean_subgoal": float(np.mean([r["variants"][v]["subgoal"] for r in sel])) if sel else None}
        for v in VARIANTS:
            if v == "max":
                continue
            wins = sum(r["variants"]["max"]["success"] > r["variants"][v]["success"] for r in sel)
            losses = sum(r["variants"]["max"]["success"] < r["variants"][v]["success"] for r in sel)
            block[f"max_vs_{v}"] = {"wins": wins, "losses": losses}
        score = np.array([r["variants"][v]["pred_value"] for r in sel for v in VARIANTS if v != "original"])
        label = np.array([r["variants"][v]["success"] for r in sel for v in VARIANTS if v != "original"], bool)
        block["value_auc"] = roc_auc(score[label], score[~label]) if len(score) else float("nan")
        block["value_within_state"] = within_state_ranking(sel)
        block["real_value_within_state"] = within_state_ranking(sel, "real_value")
        block.update(real_value_figures(sel))
        out[subset] = block
    return out


if __name__ == "__main__":
    main()
