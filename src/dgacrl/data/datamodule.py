"""Lightning DataModule over a directory of episodes: split by episode, windows, batches."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import torch
from torch.utils.data import DataLoader

from dgacrl.data.episode import list_episodes, load_episode, split_episodes
from dgacrl.data.windows import EpisodeWindows, WindowConfig
from dgacrl.models.language import InstructionVocab


def _identity(batch):
    return batch


class EndlessWeightedSampler(torch.utils.data.Sampler):
    """Indices drawn with replacement in proportion to ``weights [N]``, without end, a block of ``block`` at a
    time (torch's ``WeightedRandomSampler`` would draw all its ``num_samples`` at once)."""

    def __init__(self, weights: torch.Tensor, generator: torch.Generator, block: int = 4096):
        self.weights, self.generator, self.block = weights.double(), generator, block

    def __iter__(self):
        while True:
            yield from torch.multinomial(self.weights, self.block, replacement=True, generator=self.generator).tolist()


class WindowDataModule(L.LightningDataModule):
    """Batches of any window dataset with ``__getitems__`` (``EpisodeWindows``, ``LabeledWindows``):
    endless random sampling with replacement for training (set ``max_steps``), in order for validation.
    A dataset with ``sampling_weight [N]`` (not None) is sampled in proportion to it, else uniformly."""

    def __init__(self, train_set, val_set=None, batch_size: int = 32, seed: int = 0):
        super().__init__()
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size=}")
        if len(train_set) == 0:
            raise ValueError("The training set is empty: nothing to train on.")
        self.train_set, self.val_set, self.batch_size, self.seed = train_set, val_set, batch_size, seed

    def train_dataloader(self) -> DataLoader:
        # under DDP every process draws its own stream (seed + rank); the samplers are endless and random, so
        # Lightning's DistributedSampler (which would list them) is off (fit.make_trainer)
        rank = self.trainer.global_rank if getattr(self, "trainer", None) is not None else 0
        g = torch.Generator().manual_seed(self.seed + 100_003 * rank)
        weight = getattr(self.train_set, "sampling_weight", None)
        if weight is None:
            sampler = torch.utils.data.RandomSampler(self.train_set, replacement=True, num_samples=10**9, generator=g)
        else:
            sampler = EndlessWeightedSampler(weight, g)
        return DataLoader(self.train_set, batch_size=self.batch_size, sampler=sampler, collate_fn=_identity)

    def val_dataloader(self):
        if self.val_set is None:
            return []
        return DataLoader(self.val_set, batch_size=max(self.batch_size, 64), shuffle=False, collate_fn=_identity)


class EpisodeDataModule(WindowDataModule):
    """Train/val ``EpisodeWindows`` from ``root`` (or explicit episode lists), split by episode.

    Batches are TensorDicts ``[B]`` gathered in one call (``EpisodeWindows.__getitems__``).
    """

    def __init__(self, root: str | Path | None = None, window: WindowConfig = WindowConfig(), batch_size: int = 32,
                 val_fraction: float = 0.1, seed: int = 0, train_episodes: list | None = None,
                 val_episodes: list | None = None, vocab: InstructionVocab | None = None):
        self.window = window
        if train_episodes is None:
            if root is None:
                raise ValueError("Give a dataset directory (root) or explicit train_episodes.")
            train_episodes, val_episodes = split_episodes(list_episodes(root), val_fraction, seed)
        train_episodes = [load_episode(e) if isinstance(e, (str, Path)) else e for e in train_episodes]
        val_episodes = [load_episode(e) if isinstance(e, (str, Path)) else e for e in (val_episodes or [])]
        self.vocab = vocab if vocab is not None else InstructionVocab(
            dict.fromkeys(m["instruction"] for _, m in train_episodes + val_episodes))
        super().__init__(EpisodeWindows(train_episodes, window, self.vocab),
                         EpisodeWindows(val_episodes, window, self.vocab) if val_episodes else None,
                         batch_size=batch_size, seed=seed)
