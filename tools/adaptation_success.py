"""Success of autonomous adaptation episodes with a pretrained bundle (per task, 95% Wilson CIs), and
optionally the adaptation of f and V on them.

    OMP_NUM_THREADS=1 python tools/adaptation_success.py BUNDLE [--episodes 20] [--embodiment franka]
        [--seed 0] [--out DIR] [--gripper-exploration 0.05] [--adapt-steps 0] [--adapt-out DIR] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import time


def main(argv: list[str] | None = None) -> dict:
    import torch

    from dgacrl.eval.stats import wilson_interval
    from dgacrl.improve.adaptation import AdaptationConfig, adapt_models, collect_adaptation_episodes
    from dgacrl.improve.precontact import GripperExploration
    from dgacrl.train.bundle import load_bundle

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("bundle")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--embodiment", default="franka")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="save the episodes here (resumable)")
    parser.add_argument("--gripper-exploration", type=float, default=0.0,
                        help="per policy step, the probability of a closure flip (AdaptationConfig.gripper_exploration)")
    parser.add_argument("--adapt-steps", type=int, default=0)
    parser.add_argument("--adapt-out", default="outputs/adapt", help="logs, checkpoints and models.pt of adapt")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    models, info = load_bundle(args.bundle)

    def progress(i, s):
        print(f"  episode {i}: {s['successes']}/{s['episodes']} successes, {s['skipped_invalid']} invalid",
              flush=True)

    eps = collect_adaptation_episodes(models, info, args.episodes, embodiment=args.embodiment, seed=args.seed,
                                      out_dir=args.out, progress=progress,
                                      cfg=AdaptationConfig(gripper_exploration=GripperExploration(args.gripper_exploration)))
    s = eps.stats
    lo, hi = wilson_interval(s["successes"], s["episodes"])
    print(f"adaptation episodes on {args.embodiment}: {s['successes']}/{s['episodes']} successes "
          f"({s['success_rate']:.0%}, 95% CI [{lo:.0%}, {hi:.0%}]); {s['skipped_invalid']} invalid skipped; "
          f"{s['episodes_per_s']:.2f} episodes/s ({s['frames'] / s['seconds']:.0f} frames/s)")
    reached = [m["reached_contact"] for _, m in eps]
    errors = [m["contact_error"] for _, m in eps if m["contact_error"] is not None]
    print(f"pre-contact reached the contact in {sum(reached)}/{len(reached)} episodes, mean error "
          f"{1000 * sum(errors) / max(len(errors), 1):.1f} mm")
    print(f"pre-contact action variation (events): {s['variation']}")
    for task, row in sorted(s["per_task"].items()):
        print(f"  {task:<9} {row['successes']:>3}/{row['episodes']:<3}")
    result = {"stats": {k: v for k, v in s.items() if k != "config"}, "ci95": [lo, hi]}
    if args.adapt_steps > 0:
        t0 = time.perf_counter()
        _, log_dir = adapt_models(models, eps, info, steps=args.adapt_steps, out=args.adapt_out)
        result["adapt"] = {"steps": args.adapt_steps, "seconds": time.perf_counter() - t0, "log_dir": log_dir}
        print(f"adapted f and V for {args.adapt_steps} steps in {result['adapt']['seconds']:.0f} s; logs: {log_dir}")
    print(json.dumps(result["stats"]["per_task"]))
    return result


if __name__ == "__main__":
    main()
