"""How near do DGAC's candidates come to the correction a failed state needs? The reach of the candidate source.

DGAC can only select what it generates. This tool asks, at the failed states of a run's iteration (every
``repair_stride``-th frame of its failed episodes, DGAC's states), how far its candidates lie from the chunk the
scripted expert gives there (``improve/oracle.py``, resumed as the demos would be: an analysis tool of
simulation, nothing in the loop asks an expert). Distances are ``oracle.chunk_distance``: the mean over the chunk
of hand 0's commanded positions (cm); ``--distance pose`` adds the rotation and the closure
(``oracle.chunk_pose_distance``: a chunk at the right place that turns or closes the hand wrongly is far). Two tables:

1. **DGAC's candidates** (Eq. comp_fm, the run's DGAC settings with the gate open, ``--candidates`` per state, per
   ``--frames`` reference frame and ``--w`` range of the composition weight): the mean over the N candidates, the
   nearest of the N (what a perfect scorer could pick), and the one V(f(o, a)) picks; beside the failing chunk's
   own distance. Also a candidate set with one reference per candidate (the N most similar successful frames,
   similarity alone): their moved chunks, and the policy's chunks under their contexts.
2. **Retrieval** (Eq. retrieval): for each way of choosing the reference — the paper's value top-k then the most
   similar, for each ``--top-k``; ``all``: similarity alone; ``oracle``: the bank frame whose moved chunk is nearest
   the expert's — the reference's own chunk moved into the failed state's frame (V2's correction) and the policy's
   chunk under that reference's context (DGAC's ``w = 1`` candidate).

If the nearest of N is as far as the failing chunk, no scorer can make DGAC's repairs corrective; if the oracle
reference is near and the retrieved one far, retrieval is what limits the candidates.

``--bank-human DIR`` adds the successful episodes of the run's task in the human-video corpus ``DIR`` (the hand's,
in the same embodiment-agnostic actions) to the reference bank: would a bank of human videos hold nearer
corrections, and would retrieval find them?

    python tools/candidate_reach.py RUN --iteration 1 [--candidates 16] [--frames failed,object] \
        [--w 0.1:1,1:1] [--top-k 8,128,all] [--before STEP] [--distance position|pose] [--bank-human DIR] \
        [--json OUT.json]
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import torch

from dgacrl import keys


@dataclass
class Reach:
    """Distances (cm) to the expert's chunk over the failed states, of one candidate source."""

    source: str
    mean_cm: float  # mean over states (and over the N candidates in table 1)
    nearest_cm: float | None  # table 1: the nearest of the N candidates, mean over states
    selected_cm: float | None  # table 1: the candidate V(f(o, a)) ranks first; table 2: the policy under the reference
    within_3cm: float  # share of states with a candidate (table 1: the nearest; table 2: the moved chunk) < 3 cm

    def line(self) -> str:
        extra = "" if self.nearest_cm is None else f" | {self.nearest_cm:.1f}"
        return f"| {self.source} | {self.mean_cm:.1f}{extra} | {self.selected_cm:.1f} | {self.within_3cm:.0%} |"


@dataclass
class StateProfile:
    """What DGAC's failed states are, what the expert does there, and which bank frames hold its correction."""

    closed_hand: float  # share of failed states whose hand 0 is closed (wrist closure > 0.5)
    hand_object_cm: float  # mean distance of hand 0 to the nearest object token
    expert_travel_cm: float  # mean distance from the hand to where the expert's chunk ends
    expert_opens: float  # share of states where the expert's chunk ends with the hand open (closure < 0.5)
    reference_step: dict[str, float]  # per retrieval: the mean step of the chosen frame in its episode
    reference_early: dict[str, float]  # per retrieval: share of chosen frames in the first 10 steps

    def text(self) -> str:
        rows = [f"- failed states: hand closed {self.closed_hand:.0%}, {self.hand_object_cm:.1f} cm from the nearest "
                f"object; the expert's chunk ends {self.expert_travel_cm:.1f} cm away, with the hand open in "
                f"{self.expert_opens:.0%}"]
        rows += [f"- {name}: the frame's step in its episode {self.reference_step[name]:.1f} on average, "
                 f"{self.reference_early[name]:.0%} within the first 10 steps" for name in self.reference_step]
        return "\n".join(rows)


def state_profile(all_set, reference, td, expert, choices: dict) -> StateProfile:
    """``StateProfile`` of failed states ``td [B]``, the expert's chunks ``[B, H, 20]`` and each retrieval's chosen
    bank rows ``choices[name] [B]`` (rows of the global window indices ``reference``; -1: none)."""
    from dgacrl.dgac.frame import hand_object_distance
    from dgacrl.geometry import CLOSURE, POS

    hand = td[keys.WRIST][:, POS].float()
    gap = hand_object_distance(td)
    step = all_set.frame_step[reference].float()
    picked = {name: j[j >= 0] for name, j in choices.items()}
    return StateProfile(
        closed_hand=float((td[keys.WRIST][:, CLOSURE] > 0.5).float().mean()),
        hand_object_cm=100 * float(gap.min(1).values.mean()),
        expert_travel_cm=100 * float((expert[:, -1, POS] - hand).norm(dim=-1).mean()),
        expert_opens=float((expert[:, -1, CLOSURE] < 0.5).float().mean()),
        reference_step={n: float(step[j].mean()) for n, j in picked.items()},
        reference_early={n: float((step[j] < 10).float().mean()) for n, j in picked.items()})


def _w_range(text: str) -> tuple[float, float]:
    lo, _, hi = text.partition(":")
    return float(lo), float(hi or lo)


def human_references(corpus: str, task: str) -> list:
    """``[(TensorDict, meta)]``: the successful episodes of ``task`` in the human-video corpus ``corpus``
    (``SystemExit`` when it has none)."""
    from dgacrl.data.episode import list_episodes, load_episode

    try:
        paths = list_episodes(corpus)
    except FileNotFoundError as e:
        raise SystemExit(f"--bank-human {corpus}: {e}") from None
    episodes = [(td, meta) for td, meta in map(load_episode, paths) if meta["success"] and meta.get("task") == task]
    if not episodes:
        raise SystemExit(f"--bank-human {corpus}: no successful {task!r} episode in the corpus.")
    return episodes


def policy_under(policy, windows, steps: int, seed: int = 0) -> torch.Tensor:
    """The policy's chunk ``[B, H, 20]`` under the contexts of ``windows [B]`` alone (DGAC's ``w = 1`` candidate)."""
    from dgacrl.dgac import candidates as C

    with torch.no_grad():
        h = policy.encode(windows, indicator=1)
        b = windows.batch_size[0]
        eps = torch.randn(b, 1, policy.horizon, policy.action_dim, generator=torch.Generator().manual_seed(seed))
        return C.sample_candidates(policy, h, h, torch.ones(b, 1), eps, steps)[:, 0].float()


def main(argv: list[str] | None = None) -> int:
    from dgacrl.config import parse_assignments
    from dgacrl.data.windows import EpisodeWindows
    from dgacrl.dgac import DGACConfig, DGACTransform
    from dgacrl.dgac import candidates as C
    from dgacrl.dgac import retrieval as R
    from dgacrl.eval.probe import load_iteration
    from dgacrl.improve.iteration import dgac_inputs, failed_frames
    from dgacrl.improve.loop import read_run
    from dgacrl.improve.oracle import DISTANCES, expert_corrections, nearest_reference
    from dgacrl.improve.run_setup import run_env

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run")
    ap.add_argument("--iteration", type=int, default=1)
    ap.add_argument("--candidates", type=int, default=16, help="DGAC's N per state")
    ap.add_argument("--frames", default="failed,object", help="reference frames of table 1 (dgac.reference_frame)")
    ap.add_argument("--w", default="0.1:1,1:1", help="composition-weight ranges LOW:HIGH of table 1 (paper 0.1:1)")
    ap.add_argument("--top-k", default="8,128,all", help="value top-k of table 2's retrievals; all: similarity alone")
    ap.add_argument("--distance", default="position", choices=("position", "pose"),
                    help="position: oracle.chunk_distance (hand 0's commanded positions); pose: chunk_pose_distance "
                         "(also the rotation and the closure, 1 rad or a full closure = 5 cm)")
    ap.add_argument("--before", type=int, default=None,
                    help="only the failed states before this step of their episode (e.g. 30: the approach and the "
                         "grasp, before a missed grasp is carried on)")
    ap.add_argument("--bank-human", default=None, metavar="DIR",
                    help="add the successful episodes of the run's task in this human-video corpus to the bank")
    ap.add_argument("--set", action="append", default=[], help="dgac.* overrides, key=value (e.g. dgac.value=adapted)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(message)s")
    if args.bank_human and not Path(args.bank_human).is_dir():
        raise SystemExit(f"--bank-human {args.bank_human}: no such directory (a human-video corpus, e.g. "
                         "CACHE/pretrain_*/human).")
    torch.set_num_threads(1)
    t0 = time.perf_counter()
    run, k = Path(args.run), args.iteration
    cfg, models, info, _, succ, fail = load_iteration(run, k, read_run(run)[0])
    overrides = parse_assignments(args.set)
    if any(not key.startswith("dgac.") or not hasattr(cfg.dgac, key[5:]) for key in overrides):
        raise SystemExit(f"--set {args.set}: only dgac.* settings (DGACSchema fields) can be set.")
    cfg = replace(cfg, dgac=replace(cfg.dgac, **{key[5:]: v for key, v in overrides.items()}))
    cfg.validate()
    human = human_references(args.bank_human, cfg.task) if args.bank_human else []
    all_set = EpisodeWindows(succ + human + fail, replace(info["window"], indicator=1), info["vocab"])
    failed = failed_frames(all_set, cfg.profile.repair_stride)
    if args.before is not None:
        failed = failed[all_set.frame_step[failed] < args.before]
    reference = torch.nonzero(all_set.ep_success[all_set.frame_episode]).squeeze(-1)
    if len(failed) == 0 or len(reference) == 0:
        raise SystemExit(f"{run} iteration {k} has {len(failed)} failed states and {len(reference)} successful "
                         "frames: nothing to measure.")
    env = run_env(cfg, info)
    try:
        expert = expert_corrections(env, all_set, failed, to_end=False, resume="state")[0]["action_chunk"]
    finally:
        env.close()
    td, refs = all_set.__getitems__(failed), all_set.__getitems__(reference)
    B, M, d = len(failed), len(reference), cfg.dgac
    models = dgac_inputs(cfg, models, None, run)[0]  # the V DGAC uses (dgac.value; --set dgac.value=adapted)
    policy, value = models["policy"].eval(), models["value"].eval()
    chunk_distance = DISTANCES[args.distance]
    own = chunk_distance(td[keys.ACTION_CHUNK], expert)
    print(f"{run} iteration {k}: {B} failed states, bank {M} successful frames ({len(human)} human episodes); "
          f"the failing chunk is "
          f"{100 * own.mean():.1f} cm from the expert's ({(own < 0.03).float().mean():.0%} within 3 cm)", flush=True)

    candidates: list[Reach] = []
    for frame in args.frames.split(","):
        for w in args.w.split(","):
            lo, hi = _w_range(w)
            tr = DGACTransform(policy, models["dynamics"], value, DGACConfig.from_schema(
                d, n_candidates=args.candidates, delta_v=2.0, delta_s=0.0, selection="none", seed=cfg.seed,
                reference_frame=frame, w_low=lo, w_high=hi)).set_reference(refs)
            dist, picked = [], []
            for rows in torch.arange(B).split(d.batch_size):
                ref = tr(td[rows].clone())[keys.RETRIEVED_INDEX]
                chunks, values, _ = tr.candidates(td[rows], ref)
                n = chunks.shape[1]
                dd = chunk_distance(chunks.flatten(0, 1), expert[rows].repeat_interleave(n, 0)).view(len(rows), n)
                dist.append(dd)
                picked.append(dd.gather(1, values.argmax(1, keepdim=True)).squeeze(1))
            dist, picked = torch.cat(dist), torch.cat(picked)
            nearest = dist.min(1).values
            candidates.append(Reach(f"DGAC, reference_frame={frame}, w ~ U({lo:g}, {hi:g})", 100 * float(dist.mean()),
                                    100 * float(nearest.mean()), 100 * float(picked.mean()),
                                    float((nearest < 0.03).float().mean())))

    with torch.no_grad():
        v_q = value(td).float()
        v_b = torch.cat([value(refs[i : i + 256]).float() for i in range(0, M, 256)])
    similarity = R.make_similarity(d.similarity, sigma_s=d.sigma_s)
    q_feat, b_feat = similarity.features(td, value), similarity.features(refs, value)
    frame = "object" if "object" in args.frames.split(",") else args.frames.split(",")[0]
    # the transform's own reference pieces in this frame: moved chunks (reference_chunk), moved contexts
    # (reference_window), the most similar frames (similar_references) and their chunks as scored candidates
    ref_tr = DGACTransform(policy, models["dynamics"], value, DGACConfig.from_schema(
        d, n_candidates=args.candidates, delta_v=2.0, delta_s=0.0, selection="none", seed=cfg.seed,
        reference_frame=frame, candidate_source="references")).set_reference(refs)
    choices: dict[str, torch.Tensor] = {}
    for kk in args.top_k.split(","):
        top = M if kk == "all" else min(int(kk), M)
        name = "similarity alone (top-k = all)" if kk == "all" else f"value top-{top}, then the most similar (paper)"
        choices[name] = R.retrieve(v_q, v_b, q_feat, b_feat, similarity, top, td.get(keys.INSTRUCTION_ID, None),
                                   refs.get(keys.INSTRUCTION_ID, None)).index
    # the bank frame whose moved chunk is nearest the expert's
    choices["oracle: the frame nearest the expert's chunk"] = nearest_reference(ref_tr, td, expert, chunk_distance)
    profile = state_profile(all_set, reference, td, expert, choices)
    print("What the failed states are and where their best references lie:\n" + profile.text(), flush=True)
    # one reference per candidate: the N most similar successful frames (similarity alone), each giving its moved
    # chunk (V2) and the policy's chunk under its context (w = 1); V(f(o, a)) picks among the N as DGAC would
    batches = torch.arange(B).split(d.batch_size)
    none = torch.zeros(B, dtype=torch.long)  # candidate_source=references retrieves its own references
    moved_cands = [ref_tr.candidates(td[rows], none[rows]) for rows in batches]  # chunks, V(f) as DGAC scores them
    top = ref_tr.similar_references(td, args.candidates)
    f = models["dynamics"].eval()
    for kind in ("moved chunk", "policy under it"):
        if kind == "moved chunk":
            chunks = torch.cat([c for c, _, _ in moved_cands])
            values = torch.cat([v for _, v, _ in moved_cands])
        else:
            chunks = torch.stack([policy_under(policy, ref_tr.reference_window(td, top[:, j]), d.policy_steps, seed=j)
                                  for j in range(top.shape[1])], 1)  # [B, N, H, 20]
            noise = C.draw_noise(torch.Generator().manual_seed(cfg.seed), B, chunks.shape[1], tuple(chunks.shape[2:]),
                                 (f.Lz, f.D), (f.Lp, f.Hp))
            with torch.no_grad():
                values = torch.cat([C.score_candidates(f, value, td[rows], chunks[rows], noise.eps_z[rows],
                                                       noise.eps_p[rows], d.dynamics_steps, d.wrist_pose)
                                    for rows in batches])
        n = chunks.shape[1]
        dist = chunk_distance(chunks.flatten(0, 1), expert.repeat_interleave(n, 0)).view(B, n)
        nearest = dist.min(1).values
        picked = dist.gather(1, values.argmax(1, keepdim=True)).squeeze(1)
        candidates.append(Reach(f"one reference per candidate, the {n} most similar ({frame} frame): {kind}",
                                100 * float(dist.mean()), 100 * float(nearest.mean()), 100 * float(picked.mean()),
                                float((nearest < 0.03).float().mean())))

    retrieval: list[Reach] = []
    for name, j in choices.items():
        ok = j >= 0
        jj = j.clamp_min(0)
        moved = chunk_distance(ref_tr.reference_chunk(td, jj), expert)[ok]
        under = chunk_distance(policy_under(policy, ref_tr.reference_window(td, jj), d.policy_steps), expert)[ok]
        retrieval.append(Reach(name, 100 * float(moved.mean()), None, 100 * float(under.mean()),
                               float((moved < 0.03).float().mean())))

    print(f"\nDGAC's candidates (N = {args.candidates}, gate open): {args.distance} distance to the expert's chunk, cm")
    print("| source | mean of N | nearest of N | V(f)'s pick | nearest < 3 cm |\n|---|---|---|---|---|")
    print(f"| the failing chunk itself | {100 * own.mean():.1f} | | | {(own < 0.03).float().mean():.0%} |")
    for r in candidates:
        print(r.line())
    print(f"\nRetrieval (reference_frame={frame}): {args.distance} distance to the expert's chunk, cm")
    print("| reference | its moved chunk (V2) | the policy under it (w = 1) | moved chunk < 3 cm |\n|---|---|---|---|")
    for r in retrieval:
        print(r.line())
    result = {"run": str(run), "iteration": k, "before": args.before, "distance": args.distance,
              "failed_states": B, "bank": M, "bank_human_episodes": len(human), "profile": asdict(profile),
              "own_cm": 100 * float(own.mean()), "own_within_3cm": float((own < 0.03).float().mean()),
              "candidates": [asdict(r) for r in candidates], "retrieval_frame": frame,
              "retrieval": [asdict(r) for r in retrieval], "seconds": time.perf_counter() - t0}
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
