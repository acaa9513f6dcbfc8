"""Fine-tune only the dynamics model of a bundle with another flow-time distribution / visual-loss weight
and print the held-out point-flow errors vs. the copy-last and constant-velocity baselines.

    python tools/ablate_dynamics.py BUNDLE DATA_DIR [--tau-dist beta] [--visual-weight 1] [--steps 600]
"""

from __future__ import annotations

import argparse
import tempfile
from dataclasses import replace

import torch


def main(argv=None) -> None:
    from dgacrl.config import TrainerSchema
    from dgacrl.data.episode import list_episodes, split_episodes
    from dgacrl.data.windows import EpisodeWindows
    from dgacrl.eval.pretrain_metrics import dynamics_metrics
    from dgacrl.train.bundle import load_bundle
    from dgacrl.train.fit import fit
    from dgacrl.train.module import LossWeights

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("bundle")
    ap.add_argument("data")
    ap.add_argument("--tau-dist", default="uniform")
    ap.add_argument("--visual-weight", type=float, default=100.0)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    models, info = load_bundle(args.bundle)
    dyn = models["dynamics"]
    dyn.cfg = replace(dyn.cfg, tau_dist=args.tau_dist, visual_weight=args.visual_weight)
    train, val = split_episodes(list_episodes(args.data), 0.1, 0)
    train_set = EpisodeWindows(train, info["window"], info["vocab"])
    val_set = EpisodeWindows(val, info["window"], info["vocab"])
    with tempfile.TemporaryDirectory() as out:
        fit(models, train_set, LossWeights(0, 1, 0), args.steps, out,
            TrainerSchema(max_steps=args.steps, batch_size=32, val_every=10**6, checkpoint_every=10**6), resume=False)
    predict = dyn.predict
    for steps in (1, 10):
        dyn.predict = lambda td, a, steps=steps, **kw: predict(td, a, steps=steps, **kw)
        m = dynamics_metrics(dyn, val_set, max_windows=256)
        print(f"tau_dist={args.tau_dist} visual_weight={args.visual_weight} flow_steps={steps}: "
              f"model {m['model_error']:.4f} m, copy-last {m['copy_last_error']:.4f} m, "
              f"constant-velocity {m['constant_velocity_error']:.4f} m; moving windows: improvement over the best "
              f"baseline {m['moving']['improvement_over_best_baseline']:+.3f}")


if __name__ == "__main__":
    main()
