"""Cross-fitted value models (improve/crossfit.py): folds by episode, routing, and out-of-fold training."""

import torch
from tensordict import TensorDict
from torch import nn

from dgacrl import keys
from dgacrl.improve.crossfit import CrossFitValue, episode_folds


class Const(nn.Module):
    def __init__(self, c: float):
        super().__init__()
        self.c = c

    def forward(self, td):
        return torch.full((td.batch_size[0],), self.c)


def test_folds_are_balanced_within_each_outcome_and_seeded():
    success = torch.tensor([True] * 7 + [False] * 5)
    fold = episode_folds(success, 2, seed=3)
    assert set(fold.tolist()) == {0, 1}
    for outcome in (True, False):
        counts = torch.bincount(fold[success == outcome], minlength=2)
        assert (counts.max() - counts.min()) <= 1  # both folds see both outcomes
    assert abs(int((fold == 0).sum()) - int((fold == 1).sum())) <= 1
    assert torch.equal(fold, episode_folds(success, 2, seed=3))
    try:
        episode_folds(success, 1)
    except ValueError as err:
        assert "folds >= 2" in str(err)
    else:
        raise AssertionError("folds=1 must be refused")


def test_each_fold_model_is_fine_tuned_without_its_fold(monkeypatch):
    import dgacrl.train.fit as fit_module
    from dgacrl.improve.crossfit import fit_crossfit_values

    class Windows:  # the EpisodeWindows attributes fit_crossfit_values reads
        ep_success = torch.tensor([True, False, True, False, True, False])
        frame_episode = torch.repeat_interleave(torch.arange(6), 3)

        def __len__(self):
            return 18

    seen = []
    monkeypatch.setattr(fit_module, "fit", lambda trio, train, weights, steps, out, cfg, seed=0, resume=True: seen.append(
        (trio["value"], set(Windows.frame_episode[train.indices].tolist()), weights)))
    value = nn.Linear(2, 1)
    cf = fit_crossfit_values(value, {"policy": nn.Linear(1, 1), "dynamics": nn.Linear(1, 1)}, Windows(), 2, 5,
                             "unused", None, seed=0)
    assert len(seen) == 2
    for k, (v_k, episodes, weights) in enumerate(seen):
        assert v_k is cf.fold_value(k) and v_k is not value  # a copy of V, not V itself
        assert episodes == {e for e in range(6) if int(cf.fold[e]) != k}
        assert weights.policy == 0 and weights.dynamics == 0 and weights.td == 10.0


def test_crossfit_value_routes_each_window_to_its_folds_model():
    fold = torch.tensor([0, 1, 1, 0])  # episode -> fold
    v = CrossFitValue([Const(-1.0), Const(2.0)], fold)
    td = TensorDict({keys.EPISODE: torch.tensor([3, 1, 0, 2, 2])}, batch_size=[5])
    assert v(td).tolist() == [-1.0, 2.0, -1.0, 2.0, 2.0]
    assert v.fold_value(1).c == 2.0 and v.folds == 2
