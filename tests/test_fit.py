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
