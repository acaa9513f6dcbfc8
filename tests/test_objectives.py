"""Tests for dgacrl.objectives: the TorchRL LossModules wrap the models' losses and follow TorchRL's contract."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.objectives import LossModule

from dgacrl import keys
from dgacrl.models.policy import NULL_INDICATOR, drop_indicator
from dgacrl.objectives import DynamicsLoss, FlowBCLoss, ValueLoss
from tests.model_helpers import tiny_models

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def tiny():
    return tiny_models()


def _seeded(fn, seed: int = 3):
    torch.manual_seed(seed)
    return fn()


def _losses(tiny):
    models, _ = tiny
    return {"policy": (FlowBCLoss(models.policy), "loss_policy"),
            "dynamics": (DynamicsLoss(models.dynamics), "loss_dynamics"),
            "value": (ValueLoss(models.value, td_weight=10.0), "loss_value")}


@pytest.mark.parametrize("name", ["policy", "dynamics", "value"])
def test_loss_entries_sum_to_the_model_objective(tiny, name) -> None:
    models, td = tiny
    loss_module, total_key = _losses(tiny)[name]
    assert isinstance(loss_module, LossModule)
    out = _seeded(lambda: loss_module(td))
    assert isinstance(out, TensorDict) and out.batch_size == torch.Size([])
    assert set(loss_module.out_keys) == set(out.keys())
    total = sum(v for k, v in out.items() if k.startswith("loss_"))
    kwargs = {"td_weight": 10.0} if name == "value" else {}
    ref = _seeded(lambda: models[name].loss(td, **kwargs))[total_key]
    assert torch.allclose(total, ref)
    for k, v in out.items():
        assert v.requires_grad == k.startswith("loss_"), k  # mse_* are detached logs


@pytest.mark.parametrize("name", ["policy", "dynamics", "value"])
def test_backward_reaches_the_model(tiny, name) -> None:
    models, td = tiny
    loss_module, _ = _losses(tiny)[name]
    models[name].zero_grad(set_to_none=True)
    out = _seeded(lambda: loss_module(td))
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    grads = [p.grad for p in models[name].parameters() if p.grad is not None]
    assert grads and any(g.abs().sum() > 0 for g in grads)
    models[name].zero_grad(set_to_none=True)


def test_set_keys_reads_renamed_entries(tiny) -> None:
    models, td = tiny
    loss = FlowBCLoss(models.policy)
    ref = _seeded(lambda: loss(td))["loss_policy"]
    renamed = td.clone()
    renamed["expert_chunk"] = renamed.pop(keys.ACTION_CHUNK)
    loss.set_keys(action_chunk="expert_chunk")
    assert "expert_chunk" in loss.in_keys
    assert torch.equal(_seeded(lambda: loss(renamed))["loss_policy"], ref)
    with pytest.raises(ValueError, match="not an accepted tensordict key"):
        loss.set_keys(actions="x")


def test_value_loss_reads_torchrl_style_next_reward(tiny) -> None:
    models, td = tiny
    td = td.clone()
    td[keys.REWARD] = torch.linspace(-1, 1, 8)
    ref = ValueLoss(models.value, td_weight=10.0)(td)
    trl = td.clone()
    trl[keys.NEXT, keys.REWARD] = trl.pop(keys.REWARD)
    trl[keys.NEXT, keys.DONE] = trl.pop(keys.DONE)
    loss = ValueLoss(models.value, td_weight=10.0)
    loss.set_keys(reward=(keys.NEXT, keys.REWARD), done=(keys.NEXT, keys.DONE))
    out = loss(trl)
    assert torch.allclose(out["loss_td"], ref["loss_td"]) and float(out["loss_td"].detach()) > 0


def test_value_loss_weights(tiny) -> None:
    models, td = tiny
    assert float(ValueLoss(models.value)(td)["loss_td"].detach()) == 0.0  # pretraining default: no TD term
    a, b = ValueLoss(models.value, td_weight=1.0)(td), ValueLoss(models.value, td_weight=10.0)(td)
    assert torch.allclose(10 * a["loss_td"], b["loss_td"]) and torch.allclose(a["mse_td"], b["mse_td"])
    with pytest.raises(ValueError, match="td_weight >= 0"):
        ValueLoss(models.value, td_weight=-1.0)


def test_dynamics_loss_visual_weight(tiny) -> None:
    models, td = tiny
    out = _seeded(lambda: DynamicsLoss(models.dynamics)(td))
    assert torch.allclose(out["loss_visual"], 100.0 * out["mse_visual"])
    assert torch.allclose(out["loss_points"], out["mse_points"])


def test_flow_bc_indicator_dropout_and_weights(tiny) -> None:
    models, td = tiny
    ind = torch.tensor([0, 1] * 4)
    assert torch.equal(drop_indicator(ind, 0.0), ind)
    assert torch.all(drop_indicator(ind, 1.0) == NULL_INDICATOR)
    frac = (drop_indicator(torch.zeros(4000, dtype=torch.long), 0.3) == NULL_INDICATOR).float().mean()
    assert abs(float(frac) - 0.3) < 0.03
    # dropout 1 trains the unconditional (null-indicator) field only
    dropped = _seeded(lambda: FlowBCLoss(models.policy, indicator_dropout=1.0)(td))["loss_policy"]
    null = td.clone()
    null[keys.INDICATOR] = torch.full((8,), NULL_INDICATOR)

    def ref():
        torch.rand(8)  # the RNG draw of drop_indicator
        return models.policy.loss(null)["loss_policy"]

    assert torch.allclose(dropped, _seeded(ref))
    # per-sample weights (AWR): zero weights give a zero loss, doubling doubles it
    td = td.clone()
    td["w"] = torch.zeros(8)
    assert float(FlowBCLoss(models.policy, weight_key="w")(td)["loss_policy"].detach()) == 0.0
    td["w"] = torch.full((8,), 2.0)
    one = _seeded(lambda: FlowBCLoss(models.policy)(td))["loss_policy"]
    two = _seeded(lambda: FlowBCLoss(models.policy, weight_key="w")(td))["loss_policy"]
    assert torch.allclose(two, 2 * one)
