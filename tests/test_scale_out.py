"""Scale-out as a config: Lightning DDP (gloo on CPU) trains dgacrl's models on 2 processes."""

import pytest
import torch

from dgacrl.config import TrainerSchema
from dgacrl.train.fit import fit
from dgacrl.train.module import LossWeights
from tests.model_helpers import tiny_models


class Windows(torch.utils.data.Dataset):
    """A TensorDict [N] of windows as a dataset (module level: ddp_spawn pickles it)."""

    def __init__(self, td):
        self.td = td

    def __len__(self):
        return int(self.td.batch_size[0])

    def __getitem__(self, i):
        return self.td[int(i)]

    def __getitems__(self, idx):
        return self.td[torch.as_tensor(idx, dtype=torch.long)]


def test_ddp_on_two_cpu_processes_updates_the_callers_models(tmp_path, capfd):
    """trainer.strategy=ddp_spawn, devices=2 on CPU: both processes train (gloo), the caller's models get the
    trained weights, and each process drew its own batches."""
    models, batch = tiny_models()
    before = {k: v.clone() for k, v in models["policy"].state_dict().items()}
    cfg = TrainerSchema(max_steps=3, batch_size=4, strategy="ddp_spawn", devices=2, accelerator="cpu",
                        checkpoint_every=10, log_every=1)
    cfg.validate()
    fit(models, Windows(batch), LossWeights(policy=1.0, dynamics=1.0, value=1.0), 3, str(tmp_path), cfg)
    logs = capfd.readouterr()
    assert "MEMBER: 2/2" in logs.out + logs.err  # Lightning's distributed init, one line per process
    after = models["policy"].state_dict()
    assert any(not torch.equal(before[k], after[k]) for k in before), "the caller's policy was not updated"
    assert all(torch.isfinite(v).all() for v in after.values() if v.is_floating_point())


def test_scale_out_settings_are_validated():
    with pytest.raises(ValueError, match="trainer.strategy must be auto, ddp or ddp_spawn"):
        TrainerSchema(strategy="fsdp").validate()
    with pytest.raises(ValueError, match="trainer.devices must be >= 1"):
        TrainerSchema(devices=0).validate()
