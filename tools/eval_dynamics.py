"""Held-out dynamics figures of a bundle (``eval.pretrain_metrics.dynamics_metrics``): point error at t+H-1
vs. copy-last and constant-velocity, and with another window's action chunk (does f use the action?).

    python tools/eval_dynamics.py BUNDLE --data EPISODE_DIR [--val-fraction 0.1]   # e.g. the human corpus
    python tools/eval_dynamics.py BUNDLE --store RUN_DIR                           # a run's robot episodes

With ``--data`` the validation split of ``dgacrl pretrain`` (same fraction and seed) is used; with
``--store`` every episode of the run's experience store (these were trained on: an in-sample figure).
"""

from __future__ import annotations

import argparse
from dataclasses import replace
from pathlib import Path

import torch


def main(argv: list[str] | None = None) -> dict:
    from dgacrl.data.episode import list_episodes, split_episodes
    from dgacrl.data.windows import EpisodeWindows
    from dgacrl.eval.pretrain_metrics import dynamics_metrics
    from dgacrl.train.bundle import load_bundle

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bundle")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", type=Path, help="an episode directory (validation split by episode)")
    src.add_argument("--store", type=Path, help="a dgacrl improve run directory (its store's episodes)")
    ap.add_argument("--val-fraction", type=float, default=0.1)
    ap.add_argument("--windows", type=int, default=512)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    models, info = load_bundle(args.bundle)
    window = replace(info["window"], indicator=1)
    if args.data is not None:
        _, val = split_episodes(list_episodes(args.data), args.val_fraction, 0)
        episodes, where = val, f"{len(val)} validation episodes of {args.data}"
    else:
        from dgacrl.improve.loop import open_store, read_run

        store = open_store(read_run(args.store)[0], info)
        try:
            episodes = store.episodes("success") + store.episodes("fail")
        finally:
            store.close()
        where = f"{len(episodes)} episodes of the store of {args.store}"
    ds = EpisodeWindows(episodes, window, info["vocab"])
    m = dynamics_metrics(models["dynamics"], ds, max_windows=args.windows)
    for name, block in (("all windows", m), ("moving windows", m["moving"])):
        print(f"{name} ({block['windows']}): model {100 * block['model_error']:.2f} cm, copy-last "
              f"{100 * block['copy_last_error']:.2f}, constant-velocity {100 * block['constant_velocity_error']:.2f}, "
              f"another window's action {100 * block['shuffled_action_error']:.2f} cm")
    print(f"({where})")
    return m


if __name__ == "__main__":
    main()
