"""Lightning overhead: the same policy training steps with ``JointModule`` + ``lightning.Trainer`` vs. a
plain PyTorch loop (same model, data, optimizer, batch, gradient clipping), in one run.

    OMP_NUM_THREADS=1 python tools/bench_train.py [--steps 60] [--batch 32] [--model policy]

Prints seconds per step of each and the ratio (goal <= 1.15).
"""

from __future__ import annotations

import argparse
import time

import lightning as L
import torch
from torch.utils.data import DataLoader, IterableDataset

from dgacrl.models import load_model_config, make_models
from dgacrl.models.factory import fit_normalizers
from dgacrl.models.synthetic import synthetic_windows
from dgacrl.train.module import JointModule, LossWeights, OptimConfig

WEIGHTS = {"policy": LossWeights(1, 0, 0), "dynamics": LossWeights(0, 1, 0), "value": LossWeights(0, 0, 1)}


class Batches(IterableDataset):
    """Endless stream of the same pre-built batches (no data cost in either loop)."""

    def __init__(self, batches):
        self.batches = batches

    def __iter__(self):
        while True:
            yield from self.batches


def _identity(batch):
    return batch


class StepTimer(L.Callback):
    def __init__(self, skip: int):
        self.skip, self.t0, self.n = skip, None, 0

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
        if batch_idx == self.skip:
            self.t0 = time.perf_counter()

    def on_train_end(self, trainer, pl_module):
        self.seconds = time.perf_counter() - self.t0


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--warmup", type=int, default=5)
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--model", choices=sorted(WEIGHTS), default="policy")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cfg = load_model_config("cpu").with_shapes(vocab_size=4)
    batches = [synthetic_windows(cfg.shapes, args.batch, seed=i) for i in range(8)]
    results = {}
    for which in ("plain", "lightning"):
        torch.manual_seed(0)
        models = make_models(cfg)
        fit_normalizers(models, batches[0])
        module = JointModule(models["policy"], models["dynamics"], models["value"], WEIGHTS[args.model],
                             OptimConfig())
        total = args.steps + args.warmup
        if which == "plain":
            opt = module.configure_optimizers()
            module.train()
            t0 = None
            for i in range(total):
                if i == args.warmup:
                    t0 = time.perf_counter()
                loss = module.compute_losses(batches[i % len(batches)])["loss"]
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(module.parameters(), 1.0)
                opt.step()
            results[which] = (time.perf_counter() - t0) / args.steps
        else:
            timer = StepTimer(args.warmup)
            trainer = L.Trainer(accelerator="cpu", devices=1, max_steps=total, logger=False,
                                enable_checkpointing=False, enable_progress_bar=False, enable_model_summary=False,
                                gradient_clip_val=1.0, callbacks=[timer])
            loader = DataLoader(Batches(batches), batch_size=None, collate_fn=_identity)
            trainer.fit(module, train_dataloaders=loader)
            results[which] = timer.seconds / args.steps
    ratio = results["lightning"] / results["plain"]
    print(f"model={args.model} batch={args.batch} steps={args.steps} threads={args.threads}")
    print(f"plain PyTorch loop : {results['plain'] * 1000:8.1f} ms/step  ({args.batch / results['plain']:.0f} samples/s)")
    print(f"Lightning Trainer  : {results['lightning'] * 1000:8.1f} ms/step  ({args.batch / results['lightning']:.0f} samples/s)")
    print(f"ratio lightning/plain: {ratio:.3f} (goal <= 1.15)")
    return {"plain_s": results["plain"], "lightning_s": results["lightning"], "ratio": ratio}


if __name__ == "__main__":
    main()
