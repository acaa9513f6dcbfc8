"""Throughput of DGAC (corrected failed states per second) at a model preset, and the effect of Euler steps.

    OMP_NUM_THREADS=2 python tools/bench_dgac.py [--preset cpu] [--bank 2000] [--states 64] [--batch 32] [--flops]
        [--single 8] [--candidates 16] [--steps 10/10,5/2,5/1,3/1,2/1] [--bf16] [--threads 2] [--reps 2]
        [--frames absolute,failed]               # DGACConfig.reference_frame values to time
        [--bundle models.pt --episodes DIR]      # trained models + recorded episodes instead of synthetic

For each ``policy_steps/dynamics_steps`` pair it prints failed states corrected per second with the states
batched (``--batch`` per chunk, ``N`` candidates each) and one at a time (best of ``--reps``), their ratio,
the mean predicted value gain of the selected candidates, where the time of a batched chunk goes (policy
sampling of the composed field, dynamics prediction, value scoring), and how far the result is from 10/10
steps with the same noise: the RMS distance (m) of the candidates' wrist positions, and for fixed candidates
the rank correlation of the predicted values and the agreement of the argmax (with a noise floor: 10 steps
with another dynamics noise).
Every state is made recoverable (``delta_v = inf, delta_s = 0``) so every state is corrected. Synthetic
data and untrained (randomized) weights give valid timings; the fidelity numbers only mean something with
``--bundle``.
"""

from __future__ import annotations

import argparse
import os
import time

import torch

from dgacrl import keys
from dgacrl.dgac import DGACConfig, DGACTransform
from dgacrl.dgac import candidates as C
from dgacrl.models import fit_normalizers, load_model_config, make_models
from dgacrl.models.synthetic import synthetic_windows


def randomize_zero_inits(models) -> None:
    """Random weights for the zero-initialized heads (an untrained model would make all candidates equal)."""
    with torch.no_grad():
        for m in models.modules():
            if isinstance(m, torch.nn.Linear) and m.weight.abs().max() == 0:
                m.weight.normal_(0.0, 0.2)


def synthetic_setup(args):
    cfg = load_model_config(args.preset)
    torch.manual_seed(0)
    models = make_models(cfg).eval()
    fit_normalizers(models, synthetic_windows(cfg.shapes, 512, seed=1))
    randomize_zero_inits(models)
    return models, synthetic_windows(cfg.shapes, args.bank, seed=2), synthetic_windows(cfg.shapes, args.states, seed=3)


def bundle_setup(args):
    from dgacrl.data.windows import EpisodeWindows
    from dgacrl.train.bundle import load_bundle

    models, info = load_bundle(args.bundle)
    paths = sorted(p.path for p in os.scandir(args.episodes) if p.is_dir())
    ds = EpisodeWindows(paths, info["window"], vocab=info["vocab"])
    g = torch.Generator().manual_seed(0)
    succ = torch.nonzero(ds.ep_success[ds.frame_episode]).squeeze(-1)
    fail = torch.nonzero(~ds.ep_success[ds.frame_episode]).squeeze(-1)
    succ = succ[torch.randperm(len(succ), generator=g)[: args.bank]]
    fail = fail[torch.randperm(len(fail), generator=g)[: args.states]]
    return models.eval(), ds.__getitems__(succ), ds.__getitems__(fail)


def transform(models, succ, **cfg) -> DGACTransform:
    return DGACTransform(models["policy"], models["dynamics"], models["value"],
                         DGACConfig(delta_v=float("inf"), delta_s=0.0, **cfg)).set_reference(succ)


def states_per_s(dgac: DGACTransform, fail, reps: int = 1) -> tuple[float, float]:
    """(failed states corrected per second, best of ``reps``; mean predicted value gain of the selection)."""
    dgac(fail[:2].clone())  # warm-up (allocator, first-call overheads)
    best = 0.0
    for _ in range(reps):
        dgac.manual_seed(dgac.cfg.seed)
        t0 = time.perf_counter()
        out = dgac(fail.clone())
        best = max(best, len(fail) / (time.perf_counter() - t0))
    assert bool(out[keys.REPAIRED].all())
    return best, float(out[keys.VALUE_GAIN].mean())


def phases(models, dgac: DGACTransform, fail, steps: tuple[int, int], n: int) -> list:
    """The three phases of a batched chunk of ``fail`` as callables, run in order: encode + sample the composed
    field, dynamics predict, value score."""
    pol, dyn, val = models["policy"], models["dynamics"], models["value"]
    noise = C.draw_noise(torch.Generator().manual_seed(0), len(fail), n, (pol.horizon, pol.action_dim),
                         (dyn.Lz, dyn.D), (dyn.Lp, dyn.Hp))
    out = {}

    def sample():
        ref = dgac.reference_context(fail, torch.arange(len(fail)))  # h~: gathered, or encoded per state
        out["chunks"] = C.sample_candidates(pol, pol.encode(fail, indicator=dgac.cfg.indicator), ref, noise.w_n,
                                            noise.eps_a, steps[0])

    def predict():
        out["z"], out["p"] = dyn.predict(fail, out["chunks"], steps=steps[1], noise=(noise.eps_z, noise.eps_p))

    def score():
        val.score_predictions(fail, out["z"].float(), out["p"].float(), wrist=out["chunks"][:, :, -1])

    return [sample, predict, score]


@torch.no_grad()
def breakdown(models, dgac: DGACTransform, fail, steps: tuple[int, int], n: int) -> tuple[float, float, float]:
    """Seconds per batched chunk of ``fail``: (encode + sample composed field, dynamics predict, value score)."""
    times = []
    with dgac._autocast():
        for phase in phases(models, dgac, fail, steps, n):
            t0 = time.perf_counter()
            phase()
            times.append(time.perf_counter() - t0)
    return tuple(times)


def flops_per_state(models, dgac: DGACTransform, fail, steps: tuple[int, int], n: int) -> tuple[float, ...]:
    """GFLOP per failed state of each phase (``phases``), counted by ``torch.utils.flop_counter`` (matmuls,
    attention, convolutions: the work that bounds a CPU). The parameters' ``requires_grad`` is off while
    counting (the counter's module tracker needs it so under no_grad) and restored after."""
    from torch.utils.flop_counter import FlopCounterMode

    params = [p for p in models.parameters() if p.requires_grad]
    for p in params:
        p.requires_grad_(False)
    out = []
    try:
        with torch.no_grad():
            for phase in phases(models, dgac, fail, steps, n):
                with FlopCounterMode(display=False) as counter:
                    phase()
                out.append(counter.get_total_flops() / len(fail) / 1e9)
    finally:
        for p in params:
            p.requires_grad_(True)
    return tuple(out)


def matmul_gflops(threads: int, width: int, seconds: float = 2.0) -> float:
    """This machine's dense fp32 matmul rate (GFLOP/s) at ``threads`` on the models' shapes: ``[4096, W] @ [W, 4W]``."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    try:
        a, b = torch.randn(4096, width), torch.randn(width, 4 * width)
        a @ b
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            a @ b
            n += 1
        return 2 * 4096 * width * 4 * width * n / (time.perf_counter() - t0) / 1e9
    finally:
        torch.set_num_threads(before)


def spearman(a, b) -> float:
    ra, rb = a.argsort(1).argsort(1).float(), b.argsort(1).argsort(1).float()
    ra, rb = ra - ra.mean(1, keepdim=True), rb - rb.mean(1, keepdim=True)
    return float(((ra * rb).sum(1) / (ra.norm(dim=1) * rb.norm(dim=1)).clamp_min(1e-9)).mean())


@torch.no_grad()
def fidelity(models, dgac: DGACTransform, fail, steps: tuple[int, int], n: int, ref_steps=(10, 10)) -> dict:
    """Effect of fewer Euler steps (and bf16) with the same noise: candidates vs ``ref_steps[0]`` fp32 policy
    steps, and values of the same (reference) candidates vs ``ref_steps[1]`` fp32 dynamics steps."""
    pol, dyn, val = models["policy"], models["dynamics"], models["value"]
    ctx = dgac.reference_context(fail, torch.arange(len(fail)))
    noise = C.draw_noise(torch.Generator().manual_seed(1), len(fail), n, (pol.horizon, pol.action_dim),
                         (dyn.Lz, dyn.D), (dyn.Lp, dyn.Hp))
    h = pol.encode(fail, indicator=dgac.cfg.indicator)
    a_ref = C.sample_candidates(pol, h, ctx, noise.w_n, noise.eps_a, ref_steps[0])  # fp32 reference
    with dgac._autocast():
        a = C.sample_candidates(pol, h, ctx, noise.w_n, noise.eps_a, steps[0])
    pos = [0, 1, 2, 10, 11, 12]
    rms = float((a - a_ref)[..., pos].reshape(-1, 2, 3).norm(dim=-1).square().mean().sqrt())
    spread = float((a_ref - a_ref.mean(1, keepdim=True))[..., pos].reshape(-1, 2, 3).norm(dim=-1).square().mean()
                   .sqrt())
    v_ref = C.score_candidates(dyn, val, fail, a_ref, noise.eps_z, noise.eps_p, ref_steps[1])
    other = C.draw_noise(torch.Generator().manual_seed(2), len(fail), n, (pol.horizon, pol.action_dim),
                         (dyn.Lz, dyn.D), (dyn.Lp, dyn.Hp))  # floor: another dynamics noise at ref_steps
    v_other = C.score_candidates(dyn, val, fail, a_ref, other.eps_z, other.eps_p, ref_steps[1])
    with dgac._autocast():
        v = C.score_candidates(dyn, val, fail, a_ref, noise.eps_z, noise.eps_p, steps[1])
    return {"rms_m": rms, "spread_m": spread, "spearman": spearman(v, v_ref),
            "argmax_agree": float((v.argmax(1) == v_ref.argmax(1)).float().mean()),
            "floor_spearman": spearman(v_other, v_ref),
            "floor_argmax": float((v_other.argmax(1) == v_ref.argmax(1)).float().mean())}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--bank", type=int, default=2000, help="reference windows M in D_succ")
    ap.add_argument("--states", type=int, default=64, help="failed states per batched measurement")
    ap.add_argument("--batch", type=int, default=32, help="failed states per chunk (DGACConfig.batch_size)")
    ap.add_argument("--single", type=int, default=8, help="failed states for the one-at-a-time measurement")
    ap.add_argument("--candidates", type=int, default=16, help="N")
    ap.add_argument("--steps", default="10/10,5/2,5/1,3/1,2/1", help="policy_steps/dynamics_steps pairs")
    ap.add_argument("--bf16", action="store_true", help="also measure bfloat16 autocast")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--indicator", type=int, default=None, help="I of both contexts (default 1; bundle: its I)")
    ap.add_argument("--bundle", default=None, help="a models.pt bundle (train/bundle.py)")
    ap.add_argument("--episodes", default=None, help="episode directory for --bundle (success flags split it)")
    ap.add_argument("--reps", type=int, default=2, help="timed repetitions; the best is reported (shared CPUs)")
    ap.add_argument("--no-fidelity", action="store_true")
    ap.add_argument("--flops", action="store_true",
                    help="also the GFLOP per corrected state of each configuration, this machine's matmul rate at "
                         "--threads, and the states/s that rate allows (the compute ceiling of the goal)")
    ap.add_argument("--frames", default=DGACConfig().reference_frame,
                    help="DGACConfig.reference_frame values, comma-separated (absolute: h~ encoded once per bank "
                         "window; failed: per failed state, in its frame)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    if args.bundle:
        models, succ, fail = bundle_setup(args)
        indicator = 2 if args.indicator is None else args.indicator  # human-pretrained: I = null
    else:
        models, succ, fail = synthetic_setup(args)
        indicator = 1 if args.indicator is None else args.indicator
    pairs = [tuple(int(x) for x in s.split("/")) for s in args.steps.split(",")]
    load = os.getloadavg()[0]
    print(f"preset={args.preset if not args.bundle else args.bundle} threads={torch.get_num_threads()} "
          f"N={args.candidates} bank M={len(succ)} failed={len(fail)} batch={args.batch} "
          f"load(1 min)={load:.2f} on {os.cpu_count()} cores")
    header = (f"{'frame':>8} {'steps P/D':>9} {'dtype':>5} | {'batched st/s':>12} {'single st/s':>11} "
              f"{'speedup':>7} | {'policy ms':>9} {'dyn ms':>7} {'value ms':>8} (chunk of {args.batch}) | gain")
    if not args.no_fidelity:
        header += " | rms vs 10 (m) [spread]  rho(V)  argmax=="
    print(header)
    floor = None
    if args.flops:
        rate = matmul_gflops(args.threads, models["policy"].cfg.width)
        print(f"matmul rate at {args.threads} thread(s): {rate:.0f} GFLOP/s ([4096, W] @ [W, 4W], W = "
              f"{models['policy'].cfg.width}); a configuration's ceiling = rate / its GFLOP per state")
    grid = [(b, pd, fr) for b in ((False, True) if args.bf16 else (False,)) for pd in pairs
            for fr in args.frames.split(",")]
    for bf16, (P, D), frame in grid:
        kw = {"n_candidates": args.candidates, "policy_steps": P, "dynamics_steps": D, "bf16": bf16,
              "indicator": indicator, "reference_frame": frame}
        batched, gain = states_per_s(transform(models, succ, batch_size=args.batch, **kw), fail, args.reps)
        single, _ = states_per_s(transform(models, succ, batch_size=1, **kw), fail[: args.single], args.reps)
        dgac = transform(models, succ, batch_size=args.batch, **kw)
        t = breakdown(models, dgac, fail[: args.batch], (P, D), args.candidates)
        line = (f"{frame:>8} {P:>5}/{D:<3} {'bf16' if bf16 else 'fp32':>5} | {batched:12.1f} {single:11.1f} "
                f"{batched / single:6.1f}x | {t[0] * 1e3:9.0f} {t[1] * 1e3:7.0f} {t[2] * 1e3:8.0f} | {gain:+.3f}")
        if not args.no_fidelity:
            f = fidelity(models, dgac, fail[: min(32, len(fail))], (P, D), args.candidates)
            line += f" | {f['rms_m']:.4f} [{f['spread_m']:.4f}]  {f['spearman']:6.3f}  {f['argmax_agree']:.2f}"
            floor = floor or f
        if args.flops:
            fl = flops_per_state(models, dgac, fail[: args.batch], (P, D), args.candidates)
            line += (f" | {sum(fl):.2f} GFLOP/state (policy {fl[0]:.2f}, dynamics {fl[1]:.2f}, value {fl[2]:.2f}); "
                     f"ceiling {rate / sum(fl):.0f} st/s")
        print(line, flush=True)
    if floor is not None:
        print(f"noise floor: 10/10 vs 10/10 with another dynamics noise: rho(V) {floor['floor_spearman']:.3f}, "
              f"argmax== {floor['floor_argmax']:.2f}; spread = RMS distance of a candidate from its state's "
              "candidate mean (m)")


if __name__ == "__main__":
    main()
