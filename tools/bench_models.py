"""Forward + backward time of each model (and one joint step) at a model preset, on one CPU thread.

    OMP_NUM_THREADS=1 python tools/bench_models.py [--preset cpu] [--batch 32] [--reps 5]

Prints token counts, parameter counts, seconds per training step per model and samples/s, plus the cost of
DGAC-style inference (policy sampling and dynamics prediction of N candidates).
"""

from __future__ import annotations

import argparse
import time

import torch

from dgacrl.models import fit_normalizers, load_model_config, make_models, parameter_counts
from dgacrl.models.config import token_counts
from dgacrl.models.synthetic import synthetic_windows


def _time(fn, reps: int) -> float:
    fn()  # warm-up
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", default="cpu")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--candidates", type=int, default=16, help="N of the DGAC inference timing (0: skip)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = load_model_config(args.preset)
    models = make_models(cfg)
    fit_normalizers(models, synthetic_windows(cfg.shapes, max(args.batch, 64), seed=1))
    td = synthetic_windows(cfg.shapes, args.batch)
    print(f"preset={args.preset} batch={args.batch} threads={torch.get_num_threads()}")
    print("tokens:", token_counts(cfg))
    print("params:", parameter_counts(models))
    total = 0.0
    for name, m in models.items():
        key = {"policy": "loss_policy", "dynamics": "loss_dynamics", "value": "loss_value"}[name]

        def step(m=m, key=key):
            m.zero_grad(set_to_none=True)
            m.loss(td)[key].backward()

        dt = _time(step, args.reps)
        total += dt
        print(f"{name:9s} fwd+bwd {dt * 1e3:7.1f} ms  {args.batch / dt:8.1f} samples/s")
    print(f"joint     fwd+bwd {total * 1e3:7.1f} ms  {args.batch / total:8.1f} samples/s")
    if args.candidates:
        n, b = args.candidates, 1
        one = td[:b]
        pol, dyn = models["policy"], models["dynamics"]
        ctx = pol.expand_context(pol.encode(one, indicator=1), n)
        dt_s = _time(lambda: pol.sample(ctx), 1)
        acts = pol.sample(ctx).reshape(b, n, cfg.shapes.chunk, cfg.shapes.action_dim)
        dt_p = _time(lambda: dyn.predict(one, acts), 1)
        steps = f"{cfg.policy.flow_steps}/{cfg.dynamics.flow_steps} Euler steps"
        print(f"DGAC inference, N={n} candidates of one state: policy sample {dt_s * 1e3:.0f} ms, "
              f"dynamics predict {dt_p * 1e3:.0f} ms ({steps})")


if __name__ == "__main__":
    main()
