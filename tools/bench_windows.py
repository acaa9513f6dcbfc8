"""Training windows read in place from a run's experience store against the same episodes copied into memory.

``EpisodeWindows.from_store`` (what the loop trains on) gathers each batch from the store's memory-mapped TorchRL
storages; ``EpisodeWindows(store.episodes(...))`` holds a copy. Both give the same windows (checked here on one
batch); the tool prints the build time, the memory the copy holds, and ms per batch of each, interleaved so
that load changes hit both alike, with their ratio.

    python tools/bench_windows.py RUN/store [--batches 300] [--batch-size 32] [--rounds 2]

Open the store of a run that is not running (a running job holds its lock): copy the directory first.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch


def _ms_per_batch(ds, batches: int, batch_size: int, seed: int) -> float:
    g = torch.Generator().manual_seed(seed)
    idx = [torch.randint(len(ds), (batch_size,), generator=g) for _ in range(batches)]
    t = time.perf_counter()
    for i in idx:
        ds.__getitems__(i)
    return (time.perf_counter() - t) / batches * 1e3


def main(argv=None) -> dict:
    from dgacrl.data.experience import STORE_FILE, ExperienceStore
    from dgacrl.data.windows import EpisodeWindows, WindowConfig

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", type=Path, help="an experience store directory (RUN/store)")
    ap.add_argument("--batches", type=int, default=300)
    ap.add_argument("--batch-size", type=int, default=32)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--history", type=int, default=15)
    ap.add_argument("--chunk", type=int, default=10)
    args = ap.parse_args(argv)
    if not (args.store / STORE_FILE).is_file():
        raise SystemExit(f"{args.store} is not an experience store (no {STORE_FILE}); pass RUN/store.")
    torch.set_num_threads(1)
    fp = json.loads((args.store / STORE_FILE).read_text())["fingerprint"]
    cfg = WindowConfig(history=args.history, chunk=args.chunk)
    rows = {}
    with ExperienceStore.open(args.store, fp) as store:
        splits = ("success", "fail") if store.counts()["fail"] else ("success",)
        t = time.perf_counter()
        copied = EpisodeWindows([e for s in splits for e in store.episodes(s)], cfg)
        build_copy = time.perf_counter() - t
        t = time.perf_counter()
        in_place = EpisodeWindows.from_store(store, splits, cfg, vocab=copied.vocab)
        build_in_place = time.perf_counter() - t
        check = torch.randint(len(copied), (64,), generator=torch.Generator().manual_seed(0))
        a, b = copied.__getitems__(check), in_place.__getitems__(check)
        same = all(torch.equal(a[k], b[k]) for k in a.keys(True, True))
        held = sum(v.numel() * v.element_size() for v in copied.frames.values(True, True))
        copy_ms, place_ms = [], []
        for r in range(args.rounds):
            copy_ms.append(_ms_per_batch(copied, args.batches, args.batch_size, r))
            place_ms.append(_ms_per_batch(in_place, args.batches, args.batch_size, r))
        rows = {"windows": len(copied), "splits": list(splits), "same_windows": same,
                "copy_mb": held / 1e6, "build_s": {"copied": build_copy, "in_place": build_in_place},
                "ms_per_batch": {"copied": min(copy_ms), "in_place": min(place_ms)},
                "in_place_over_copied": min(place_ms) / min(copy_ms)}
    print(f"{rows['windows']} windows of {'+'.join(splits)}; same windows: {same}; the copy holds "
          f"{rows['copy_mb']:.1f} MB (in place: 0)")
    print(f"build: copied {build_copy:.3f} s, in place {build_in_place:.3f} s")
    print(f"ms per {args.batch_size}-window batch (best of {args.rounds}): copied {min(copy_ms):.2f}, in place "
          f"{min(place_ms):.2f} ({rows['in_place_over_copied']:.2f}x)")
    return rows


if __name__ == "__main__":
    main()
