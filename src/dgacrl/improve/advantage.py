"""Chunk advantages and what policy extraction makes of them (paper Preliminaries, Eq. advantage;
"Advantage-Conditioned Policy Update"; Appendix "Baseline Implementation Details"; docs/improvement.md).

``A_hat(o_t, a_{t:t+H-1}) = sum_{t'=t}^{t+H-1} r_{t'} + V(o_{t+H}) - V(o_t)``, then either the improvement
indicator ``I = 1[A_hat > eps]`` with ``eps`` the 70th percentile (CFGRL / RECAP / ours) or the AWR weight
``min(exp(A_hat / beta), w_max)``.

Reward convention of the episode format: ``reward[t]`` is the reward on *arriving* at frame t, so the
reward of the action taken at t' is ``reward[t' + 1]`` and the chunk's sum runs over frames t+1..t+H. The
value model is trained to ``V_t = reward[t] + gamma (1 - done) V_{t+1}`` (data/windows.py): its output at
frame t includes the arrival reward ``reward[t]``, which the sum already counts. The Eq.'s V is the value
of the rewards still to come, ``V(o_t) - reward[t]``: identical to the model's output on every frame but
the terminal one under the sparse terminal reward, where it is ``V(o_T) - r_T`` (~0 for a fitted model),
and the bootstrap is dropped when the chunk reaches the terminal frame (``t + H >= T``).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from dgacrl import keys
from dgacrl.data.experience import SPLIT_ID, store_episode_ids, window_index
from dgacrl.data.windows import EpisodeWindows

#: RECAP / ours (Appendix "Training Details"): eps is the 70th percentile of the advantages.
DEFAULT_PERCENTILE = 70.0


# --- pure math -----------------------------------------------------------------------------------------
def chunk_advantage(reward_sum: Tensor, v_t: Tensor, v_t_plus_H: Tensor, done_within: Tensor) -> Tensor:
    """Eq. advantage, ``[B] -> [B]``: ``reward_sum + V(o_{t+H}) - V(o_t)``, the bootstrap ``V(o_{t+H})``
    replaced by 0 where the episode terminates within the chunk (``done_within`` bool)."""
    bootstrap = torch.where(done_within.to(torch.bool), torch.zeros_like(v_t_plus_H), v_t_plus_H)
    return reward_sum + bootstrap - v_t


def improvement_indicator(adv: Tensor, percentile: float = DEFAULT_PERCENTILE) -> tuple[Tensor, float]:
    """``A [N] -> (I [N] long, eps)``: ``I = 1[A > eps]``, ``eps`` the ``percentile``-th percentile of A
    (linear interpolation; on N distinct values ``round(N (1 - percentile / 100))`` entries are 1).
    CFGRL's ``I_t = 1(A_hat > eps)``; RECAP's 70th-percentile cutoff."""
    if not 0.0 <= percentile <= 100.0:
        raise ValueError(f"percentile must be in [0, 100], got {percentile}.")
    if adv.numel() == 0:
        raise ValueError("improvement_indicator needs at least one advantage (is D_succ ∪ D_repair empty?).")
    if not bool(torch.isfinite(adv).all()):
        raise ValueError("advantages contain NaN or inf; check the value model's outputs.")
    eps = torch.quantile(adv.detach().double().flatten(), percentile / 100.0)
    return (adv > eps.to(adv.dtype)).long(), float(eps)


def awr_weights(adv: Tensor, beta: float = 1.0, max_weight: float = 20.0) -> Tensor:
    """AWR (Peng et al. 2019) sample weights ``[N] -> [N]``: ``min(exp(A / beta), max_weight)`` (computed
    without overflow). Defaults are AWR's temperature 1 and weight clip 20."""
    if beta <= 0 or max_weight <= 0:
        raise ValueError(f"need beta > 0 and max_weight > 0, got {beta=}, {max_weight=}.")
    return torch.exp(torch.clamp(adv / beta, max=math.log(max_weight)))


def repair_advantages(td: TensorDictBase, real_advantage: Tensor | None = None) -> Tensor:
    """Advantages of D_repair windows ``[B]``: DGAC's predicted gain ``value_gain = V(o_hat*_{t+H-1}) -
    V(o_t)`` where ``repaired`` (the dynamics-predicted future of the relabeled chunk, no observed
    reward), else ``real_advantage [B]`` (the window's Eq. advantage on the real rollout)."""
    repaired = td[keys.REPAIRED].to(torch.bool)
    gain = td[keys.VALUE_GAIN].float()
    if real_advantage is None:
        if bool((~repaired).any()):
            raise ValueError(f"{int((~repaired).sum())} windows are not repaired; pass their real_advantage "
                             "(window_advantages on D_fail).")
        return gain
    return torch.where(repaired, gain, real_advantage.to(gain))


# --- on datasets -----------------------------------------------------------------------------------------
ValueFn = Callable[[TensorDictBase], Tensor]


@torch.no_grad()
def frame_values(value: ValueFn, dataset: EpisodeWindows, indices: Tensor, batch_size: int = 256) -> Tensor:
    """``V_psi`` of the windows at global frame ``indices [N] -> [N]`` (eval mode, no gradient)."""
    was_training = isinstance(value, nn.Module) and value.training
    if isinstance(value, nn.Module):
        value.eval()
    try:
        out = [value(dataset.__getitems__(indices[i: i + batch_size])).float().reshape(-1)
               for i in range(0, len(indices), batch_size)]
    finally:
        if was_training:
            value.train()
    return torch.cat(out) if out else torch.zeros(0)


def window_advantages(value: ValueFn, dataset: EpisodeWindows, indices: Tensor | None = None,
                      batch_size: int = 256) -> Tensor:
    """Eq. advantage of real windows: global frame ``indices [N]`` of ``dataset`` (default all) ``-> A [N]``.

    For frame t of an episode with last frame T: ``sum(reward[t+1 .. min(t+H, T)]) + V(o_{t+H}) - V(o_t)``
    with ``V(o) = V_psi(o) - reward[o]`` (module docstring) and no bootstrap when ``t + H >= T``. V is
    evaluated once per distinct frame needed. ``value(td [B]) -> [B]`` (a ``ValueModel`` or any callable).
    """
    n = len(dataset)
    g = torch.arange(n) if indices is None else torch.as_tensor(indices, dtype=torch.long).reshape(-1)
    H = dataset.cfg.chunk
    ep = dataset.frame_episode[g]
    last = dataset.ep_start[ep] + dataset.ep_len[ep] - 1
    reward = dataset.frames[keys.REWARD].double()
    csum = torch.cat([reward.new_zeros(1), reward.cumsum(0)])  # csum[i] = sum(reward[:i])
    end = torch.minimum(g + H, last)
    reward_sum = (csum[end + 1] - csum[g + 1]).float()  # frames t+1 .. end
    done_within = g + H >= last
    nxt = torch.where(done_within, g, g + H)
    need = torch.unique(torch.cat([g, nxt[~done_within]]))
    table = torch.full((n,), float("nan"))
    table[need] = frame_values(value, dataset, need, batch_size) - dataset.frames[keys.REWARD][need].float()
    return chunk_advantage(reward_sum, table[g], table[nxt], done_within)


def advantage_table(value: ValueFn, success: EpisodeWindows, fail: EpisodeWindows | None = None,
                    repairs: TensorDictBase | None = None, percentile: float = DEFAULT_PERCENTILE,
                    batch_size: int = 256) -> tuple[TensorDict, float]:
    """Per-window advantages of D_succ, D_fail and D_repair ``-> (table [N], eps)`` (paper Fig. adv_dist).

    Rows: every window of ``success`` (split 0) and of ``fail`` (split 1, real advantage of the rolled-out
    chunk; ``repaired`` True where ``repairs`` relabeled it) and every repaired row of ``repairs``
    (split 2, ``value_gain``). Columns: ``advantage``, ``indicator``, ``split``, ``episode`` (store ids,
    ``store_episode_ids``), ``step_count``, ``repaired``. The extraction set is D_succ ∪ D_repair, where
    D_repair is D_fail with the repaired windows relabeled: every row except the failed rows that were
    repaired (``~((split == 1) & repaired)``); ``eps`` is the ``percentile`` of its advantages and
    ``indicator = 1[A > eps]`` on every row. Without ``repairs`` (RECAP) it is D_succ ∪ D_fail.
    """
    parts = []
    for split, ds in (("success", success), ("fail", fail)):
        if ds is None:
            continue
        ids = store_episode_ids(ds)
        parts.append(TensorDict({
            keys.ADVANTAGE: window_advantages(value, ds, batch_size=batch_size),
            keys.SPLIT: torch.full((len(ds),), SPLIT_ID[split]),
            keys.EPISODE: ids[ds.frame_episode],
            keys.STEP: torch.arange(len(ds)) - ds.ep_start[ds.frame_episode],
            keys.REPAIRED: torch.zeros(len(ds), dtype=torch.bool),
        }, batch_size=[len(ds)]))
    if repairs is not None and repairs.batch_size[0]:
        if fail is None:
            raise ValueError("advantage_table needs the D_fail windows (fail=...) to place the repairs.")
        rep = repairs[keys.REPAIRED].to(torch.bool)
        g = window_index(fail, repairs[keys.EPISODE][rep], repairs[keys.STEP][rep])
        parts[-1][keys.REPAIRED][g] = True
        m = int(rep.sum())
        parts.append(TensorDict({
            keys.ADVANTAGE: repair_advantages(repairs[rep]),
            keys.SPLIT: torch.full((m,), SPLIT_ID["repair"]),
            keys.EPISODE: repairs[keys.EPISODE][rep].long(),
            keys.STEP: repairs[keys.STEP][rep].long(),
            keys.REPAIRED: torch.ones(m, dtype=torch.bool),
        }, batch_size=[m]))
    table = torch.cat(parts, dim=0)
    used = ~((table[keys.SPLIT] == SPLIT_ID["fail"]) & table[keys.REPAIRED])
    _, eps = improvement_indicator(table[keys.ADVANTAGE][used], percentile)
    table[keys.INDICATOR] = (table[keys.ADVANTAGE] > eps).long()
    return table, eps
