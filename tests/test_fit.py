"""The shared training stage: the EMA of the weights (trainer.ema_decay) is what a stage ends with."""

import pytest
import torch

from dgacrl.config import TrainerSchema
from dgacrl.train.fit import fit
from dgacrl.train.module import LossWeights
from tests.model_helpers import tiny_models
from tests.test_scale_out import Windows


def _trained(tmp_path, name, ema_decay):
    models, batch = tiny_models()
    cfg = TrainerSchema(max_steps=6, batch_size=4, checkpoint_every=100, log_every=1, accelerator="cpu",
                        ema_decay=ema_decay)
    cfg.validate()
    fit(models, Windows(batch), LossWeights(policy=1.0, dynamics=0.0, value=0.0), 6, str(tmp_path / name), cfg)
    return models["policy"].state_dict()


def test_ema_weights_replace_the_last_iterate(tmp_path):
    last = _trained(tmp_path, "plain", None)
    ema = _trained(tmp_path, "ema", 0.9)
    nearly_last = _trained(tmp_path, "tiny", 1e-9)  # decay ~0: the average is the last iterate
    floats = [k for k, v in last.items() if v.is_floating_point()]
    assert any(not torch.allclose(last[k], ema[k]) for k in floats), "the EMA run ended with the last iterate"
    assert all(torch.allclose(last[k], nearly_last[k], atol=1e-6) for k in floats)


def test_ema_decay_is_validated():
    with pytest.raises(ValueError, match="trainer.ema_decay must be in"):
        TrainerSchema(ema_decay=1.0).validate()


def test_ema_warmup_ramps_the_decay_up():
    from dgacrl.train.fit import ema_avg_fn

    avg, cur = torch.zeros(3), torch.ones(3)
    warm, plain = ema_avg_fn(0.999, warmup=True), ema_avg_fn(0.999, warmup=False)
    # first update: d_0 = 1 / 10, the new iterate gets 0.9 of the weight
    assert torch.allclose(warm(avg, cur, torch.tensor(0)), torch.full((3,), 0.9))
    # after 1,000 updates the horizon is ~110 steps, not the 1,000 of a plain 0.999
    assert torch.allclose(warm(avg, cur, torch.tensor(1000)), torch.full((3,), 9 / 1010))
    assert torch.allclose(plain(avg, cur, torch.tensor(1000)), torch.full((3,), 0.001))
    # the decay is capped at ema_decay
    assert torch.allclose(warm(avg, cur, torch.tensor(10 ** 7)), torch.full((3,), 0.001))


def _lr_log(tmp_path, name, **settings):
    import csv

    models, batch = tiny_models()
    cfg = TrainerSchema(max_steps=10, batch_size=4, checkpoint_every=100, log_every=1, accelerator="cpu", lr=1e-3,
                        **settings)
    cfg.validate()
    fit(models, Windows(batch), LossWeights(policy=1.0, dynamics=0.0, value=0.0), 10, str(tmp_path / name), cfg)
    (path,) = (tmp_path / name / "logs" / "csv").glob("version_*/metrics.csv")
    with path.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {int(r["step"]): float(r["lr-AdamW"]) for r in rows if r.get("lr-AdamW")}, rows


def test_lr_follows_the_schedule(tmp_path):
    """trainer.lr_schedule=cosine with lr_warmup_steps: the lr of every optimizer step (Lightning's
    LearningRateMonitor in the training's log) rises linearly, then decays as a cosine to 0 at max_steps; the
    default (constant, no warm-up) trains without a scheduler, as before."""
    import math

    lr, _ = _lr_log(tmp_path, "cosine", lr_schedule="cosine", lr_warmup_steps=3)
    want = [1e-3 * (s + 1) / 3 if s < 3 else 1e-3 * 0.5 * (1 + math.cos(math.pi * (s - 3) / 7)) for s in range(10)]
    assert sorted(lr) == list(range(10))
    assert [lr[s] for s in range(10)] == pytest.approx(want, rel=1e-6)
    assert lr[2] == pytest.approx(1e-3) and lr[9] < 1e-4  # the peak after the warm-up; nearly 0 at the end
    flat, _ = _lr_log(tmp_path, "warmup", lr_warmup_steps=4)  # constant after a warm-up
    assert [flat[s] for s in range(10)] == pytest.approx([2.5e-4, 5e-4, 7.5e-4] + [1e-3] * 7, rel=1e-6)
    none, rows = _lr_log(tmp_path, "constant")
    assert none == {} and "lr-AdamW" not in rows[0]


def test_lr_schedule_is_validated(tmp_path):
    from dgacrl.cli import main

    with pytest.raises(ValueError, match="trainer.lr_schedule must be one of constant, cosine, got 'linear'"):
        TrainerSchema(lr_schedule="linear").validate()
    with pytest.raises(ValueError, match="trainer.lr_warmup_steps must be >= 0"):
        TrainerSchema(lr_warmup_steps=-1).validate()
    with pytest.raises(SystemExit, match="trainer.lr_schedule must be one of"):  # before any work
        main(["improve", "trainer.lr_schedule=step", f"out={tmp_path}", f"hydra.run.dir={tmp_path}/h"])
    assert not (tmp_path / "stages.json").exists()


def test_training_throughput_is_lightnings_throughput_monitor(tmp_path):
    """Pretraining's samples/s (metrics.json → throughput) comes from Lightning's ThroughputMonitor, which also puts
    train/time and train/samples in the training's log (before: a hand-written meter of batch times only)."""
    import csv

    import lightning as L

    from dgacrl.data.datamodule import WindowDataModule
    from dgacrl.train.fit import make_trainer, optim_config
    from dgacrl.train.module import JointModule
    from dgacrl.train.pretrain import TrainThroughput

    models, batch = tiny_models()
    cfg = TrainerSchema(max_steps=6, batch_size=4, checkpoint_every=100, log_every=1, accelerator="cpu")
    meter = TrainThroughput()
    assert meter.samples_per_s != meter.samples_per_s  # NaN before any batch
    module = JointModule(models["policy"], models["dynamics"], models["value"], LossWeights(1.0, 0.0, 0.0),
                         optim_config(cfg))
    trainer = make_trainer(str(tmp_path), cfg, [meter], 6, val=False)
    L.seed_everything(0, verbose=False)
    trainer.fit(module, datamodule=WindowDataModule(Windows(batch), None, batch_size=4, seed=0))
    (path,) = (tmp_path / "logs" / "csv").glob("version_*/metrics.csv")
    with path.open(newline="") as fh:
        last = [r for r in csv.DictReader(fh) if r.get("train/samples")][-1]
    assert float(last["train/samples"]) == 6 * 4 and float(last["train/batches"]) == 6
    assert meter.samples_per_s == pytest.approx(24 / float(last["train/time"]))
