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

Which windows get ``I = 1`` (``cfgrl.label``, ``LABELS``; docs/improvement.md): ``paper`` (the Eq., one global
eps), ``per_step_cost`` (RECAP's reward, -1/T_max per step, on the time-to-go read off V), ``subgoal`` (eps
per subgoal of o_t), ``time_to_go`` (eps per bin of T - t) and ``outcome`` (no eps: I = 1 on every window of a
successful episode and on every DGAC-repaired window whose predicted value gain is positive, I = 0 on the real windows of failed episodes; RECAP's rule
for human interventions applied to demos, successes and repairs) and ``expert`` (the same with I = 1 only on the
demos and the gainful repairs: every rollout window, successful or not, is the policy's own behaviour, I = 0, so
that CFG contrasts the expert with the policy). In the loop every window, real or repaired, is
scored at the dynamics model's horizon ``n = H - 1`` (``extraction_labels``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from torch import Tensor, nn

from dgacrl import keys
from dgacrl.data.experience import SPLIT_ID, store_episode_ids, window_index
from dgacrl.data.windows import EpisodeWindows

#: RECAP / ours (Appendix "Training Details"): eps is the 70th percentile of the advantages.
DEFAULT_PERCENTILE = 70.0
#: the labels of ``cfgrl.label``: how Â and eps are formed (docs/improvement.md "Which windows get I = 1")
LABELS = ("paper", "per_step_cost", "subgoal", "time_to_go", "outcome", "expert")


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


def steps_to_go(v: Tensor, gamma: float, t_max: int) -> Tensor:
    """Time-to-go read off a sparse-reward value, ``[N] -> [N]`` steps: ``V = gamma^k`` for a state k steps
    before a success, so ``k = log V / log gamma``, clamped to ``[0, t_max]``; ``V <= gamma^t_max`` (no success
    within the time limit, every predicted failure) gives ``t_max``."""
    if not 0.0 < gamma < 1.0:
        raise ValueError(f"steps_to_go needs a discount gamma in (0, 1), got {gamma} (gamma = 1 carries no time).")
    if t_max < 1:
        raise ValueError(f"t_max must be >= 1, got {t_max}.")
    floor = gamma ** t_max
    k = torch.log(v.double().clamp(min=floor, max=1.0)) / math.log(gamma)
    return k.clamp(0.0, float(t_max)).to(v.dtype if v.is_floating_point() else torch.float32)


def per_step_cost_value(v: Tensor, gamma: float, t_max: int) -> Tensor:
    """RECAP's value ``U in [-1, 0]`` from V (``[N] -> [N]``): ``U = -steps_to_go(V) / t_max``, the normalized
    return of the reward ``-1`` per step, ``0`` on success, failure worth ``-1`` (= ``t_max`` steps)."""
    return -steps_to_go(v, gamma, t_max) / t_max


def per_step_cost_advantage(steps: Tensor, u_t: Tensor, u_end: Tensor, t_max: int) -> Tensor:
    """RECAP's n-step advantage ``[N] -> [N]``: ``-steps / t_max + U(o_{t+n}) - U(o_t)``; ``steps`` the
    transitions taken (``min(n, T - t)``), ``u_end`` the terminal outcome (0 success, -1 failure) where the
    episode ends within the chunk. With an exact V every window of a success gets 0: Â measures the steps
    gained beyond one per step, whatever the time-to-go."""
    return -steps.to(u_t.dtype) / t_max + u_end - u_t


def grouped_indicator(adv: Tensor, group: Tensor, percentile: float = DEFAULT_PERCENTILE) -> tuple[Tensor, Tensor]:
    """``I = 1[Â > eps_g]`` with ``eps_g`` the ``percentile`` of Â within each group (subgoal, time-to-go bin):
    ``adv [N], group [N] long -> (I [N] long, eps [N])`` (eps of each row's group). Windows are compared only
    with windows of the same group; a group of one window gets I = 0."""
    if adv.shape != group.shape:
        raise ValueError(f"adv {tuple(adv.shape)} and group {tuple(group.shape)} must have the same shape.")
    eps = torch.empty_like(adv, dtype=torch.float64)
    for g in torch.unique(group):
        m = group == g
        eps[m] = improvement_indicator(adv[m], percentile)[1]
    return (adv.double() > eps).long(), eps.to(adv.dtype)


def time_to_go_bins(time_to_go: Tensor, width: int) -> Tensor:
    """Bins of ``T - t`` (``[N] -> [N]`` long), ``width`` steps each: windows the same number of steps before
    their episode's end. Failed episodes end at the time limit, so for them this is a step-index bin."""
    if width < 1:
        raise ValueError(f"the bin width must be >= 1 step, got {width}.")
    return torch.div(time_to_go.long(), width, rounding_mode="floor")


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


@dataclass(frozen=True)
class WindowTerms:
    """The terms of Eq. advantage for real windows ``[N]`` at horizon n (frame t of an episode, last frame T).

    ``reward_sum`` = sum(reward[t+1 .. min(t+n, T)]); ``v_t``, ``v_end`` the values still to come
    ``V(o) = V_psi(o) - reward[o]`` at t and t+n (``v_end`` NaN where ``done_within``, t + n >= T);
    ``vpsi_t`` = V_psi(o_t); ``steps`` = min(n, T - t); ``success`` the episode's outcome; ``time_to_go`` = T - t.
    """

    reward_sum: Tensor
    v_t: Tensor
    v_end: Tensor
    vpsi_t: Tensor
    vpsi_end: Tensor
    done_within: Tensor
    steps: Tensor
    success: Tensor
    time_to_go: Tensor

    def paper(self) -> Tensor:
        """Eq. advantage ``[N]`` (``chunk_advantage``)."""
        return chunk_advantage(self.reward_sum, self.v_t, self.v_end, self.done_within)

    def per_step_cost(self, gamma: float, t_max: int) -> Tensor:
        """RECAP's advantage ``[N]`` (``per_step_cost_advantage``): U from V_psi, the real outcome where the
        episode ends within the chunk (0 success, -1 failure) and on the terminal frame itself (Â = 0 there)."""
        outcome = torch.where(self.success, 0.0, -1.0).to(self.vpsi_t.dtype)
        u_t = torch.where(self.time_to_go == 0, outcome, per_step_cost_value(self.vpsi_t, gamma, t_max))
        u_end = torch.where(self.done_within, outcome,
                            per_step_cost_value(torch.nan_to_num(self.vpsi_end), gamma, t_max))
        return per_step_cost_advantage(self.steps, u_t, u_end, t_max)


def window_terms(value: ValueFn, dataset: EpisodeWindows, indices: Tensor | None = None,
                 horizon: int | None = None, batch_size: int = 256) -> WindowTerms:
    """``WindowTerms`` of global frame ``indices [N]`` of ``dataset`` (default all) at ``horizon`` n (default
    the chunk H, the Eq.'s t+H). V is evaluated once per distinct frame needed."""
    n = len(dataset)
    g = torch.arange(n) if indices is None else torch.as_tensor(indices, dtype=torch.long).reshape(-1)
    h = dataset.cfg.chunk if horizon is None else int(horizon)
    if h < 1:
        raise ValueError(f"the advantage horizon must be >= 1 step, got {h}.")
    ep = dataset.frame_episode[g]
    last = dataset.ep_start[ep] + dataset.ep_len[ep] - 1
    reward = dataset.field(keys.REWARD).double()
    csum = torch.cat([reward.new_zeros(1), reward.cumsum(0)])  # csum[i] = sum(reward[:i])
    end = torch.minimum(g + h, last)
    reward_sum = (csum[end + 1] - csum[g + 1]).float()  # frames t+1 .. end
    done_within = g + h >= last
    nxt = torch.where(done_within, g, g + h)
    need = torch.unique(torch.cat([g, nxt[~done_within]]))
    vpsi = torch.full((n,), float("nan"))
    vpsi[need] = frame_values(value, dataset, need, batch_size)
    togo = vpsi - dataset.field(keys.REWARD).float()
    nan = torch.full_like(reward_sum, float("nan"))
    return WindowTerms(reward_sum=reward_sum, v_t=togo[g], v_end=torch.where(done_within, nan, togo[nxt]),
                       vpsi_t=vpsi[g], vpsi_end=torch.where(done_within, nan, vpsi[nxt]), done_within=done_within,
                       steps=end - g, success=dataset.ep_success[ep], time_to_go=last - g)


def window_advantages(value: ValueFn, dataset: EpisodeWindows, indices: Tensor | None = None,
                      batch_size: int = 256, horizon: int | None = None) -> Tensor:
    """Eq. advantage of real windows: global frame ``indices [N]`` of ``dataset`` (default all) ``-> A [N]``.

    For frame t of an episode with last frame T: ``sum(reward[t+1 .. min(t+n, T)]) + V(o_{t+n}) - V(o_t)``
    with ``V(o) = V_psi(o) - reward[o]`` (module docstring), no bootstrap when ``t + n >= T``, n = ``horizon``
    (default the chunk H). ``value(td [B]) -> [B]`` (a ``ValueModel`` or any callable).
    """
    return window_terms(value, dataset, indices, horizon, batch_size).paper()


# --- the extraction labels (cfgrl.label) ------------------------------------------------------------------
@dataclass(frozen=True)
class LabelStats:
    """What a label makes of the extraction set (``label_stats``): sizes, where the ``I = 1`` set comes from
    (shares of it), how often demo / successful windows get I = 1, and whether I tracks time-to-go."""

    label: str
    windows: int
    positive: int
    positive_from_success: float  # share of the I = 1 set: windows of successful episodes
    positive_from_fail: float  # ... real windows of failed episodes
    positive_from_repair: float  # ... DGAC-repaired windows
    demo_positive: float  # share of demo windows with I = 1
    success_positive: float  # share of successful windows with I = 1
    success_positive_early: float  # ... in the first quarter of their episode (approach)
    success_positive_late: float  # ... in the last quarter (place and release)
    corr_indicator_time_to_go: float  # Pearson corr(I, T - t) over successful windows (> 0: early favoured)
    mean_adv_success: float
    mean_adv_fail: float  # real windows of failed episodes
    mean_gain_repair: float  # Â of repaired windows (their predicted gain, same horizon and terms)

    def as_dict(self) -> dict:
        """JSON-able (NaN, e.g. the repaired mean without repairs, becomes None)."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v) for k, v in asdict(self).items()}


def _mean(x: Tensor) -> float:
    return float(x.double().mean()) if x.numel() else float("nan")


def label_stats(label: str, adv: Tensor, split: Tensor, indicator: Tensor, demo: Tensor,
                progress: Tensor, time_to_go: Tensor) -> LabelStats:
    """``LabelStats`` of one labeling. ``adv, split (0 success, 1 fail, 2 repair), indicator, demo (bool),
    progress (t / T in [0, 1]), time_to_go (T - t)``: all ``[N]``."""
    pos = indicator.bool()
    n_pos = int(pos.sum())
    succ = split == SPLIT_ID["success"]

    def share(m):
        return float((pos & m).sum()) / n_pos if n_pos else float("nan")

    def rate(m):
        return _mean(pos[m].double()) if bool(m.any()) else float("nan")

    i_s, k_s = pos[succ].double(), time_to_go[succ].double()
    corr = float("nan")
    if i_s.numel() > 1 and float(i_s.std()) > 0 and float(k_s.std()) > 0:
        corr = float(torch.corrcoef(torch.stack([i_s, k_s]))[0, 1])
    return LabelStats(
        label=label, windows=int(adv.numel()), positive=n_pos,
        positive_from_success=share(succ), positive_from_fail=share(split == SPLIT_ID["fail"]),
        positive_from_repair=share(split == SPLIT_ID["repair"]),
        demo_positive=rate(demo.bool()), success_positive=rate(succ),
        success_positive_early=rate(succ & (progress < 0.25)), success_positive_late=rate(succ & (progress >= 0.75)),
        corr_indicator_time_to_go=corr, mean_adv_success=_mean(adv[succ]),
        mean_adv_fail=_mean(adv[split == SPLIT_ID["fail"]]), mean_gain_repair=_mean(adv[split == SPLIT_ID["repair"]]))


@dataclass(frozen=True)
class ExtractionLabels:
    """The advantages and labels of one extraction set ``[N]`` (``extraction_labels``): ``split`` 0 success,
    1 fail, 2 repaired; ``indicator`` (CFGRL) or ``weight`` (AWR); ``epsilon`` the global eps (NaN for the
    grouped labels, whose per-window eps is ``epsilon_rows``); ``stats`` (``LabelStats``)."""

    label: str
    advantage: Tensor
    split: Tensor
    indicator: Tensor | None = None
    weight: Tensor | None = None
    epsilon: float | None = None
    epsilon_rows: Tensor | None = None
    stats: LabelStats | None = None

    def to_dict(self) -> dict:
        """The ``labels.pt`` form (a dict: ``eval/report.py`` and resumed iterations read it)."""
        d = {k: v for k, v in {"label": self.label, "advantage": self.advantage, "split": self.split,
                               "indicator": self.indicator, "weight": self.weight, "epsilon": self.epsilon,
                               "epsilon_rows": self.epsilon_rows}.items() if v is not None}
        if self.stats is not None:
            d["stats"] = self.stats.as_dict()
        return d


def label_advantages(label: str, terms: WindowTerms, repaired: Tensor, value_gain: Tensor, gamma: float,
                     t_max: int, horizon: int) -> Tensor:
    """Â ``[N]`` of an extraction set under ``label``: real windows from ``terms``; rows where ``repaired [N]``
    from DGAC's ``value_gain [N]`` = V_psi(ô*) - V_psi(o_t), the same horizon and reward terms as the real ones:

    - ``paper``, ``subgoal``, ``time_to_go``: ``V_psi(ô*) - V(o_t)`` (= value_gain + reward[t]); V_psi(ô*) counts
      the arrival reward as ``sum r + V(o_{t+n})`` does for real windows (sparse reward);
    - ``per_step_cost``: ``-n / t_max + U(V_psi(ô*)) - U(V_psi(o_t))``.
    """
    check_label(label)
    rep = repaired.to(torch.bool)
    if label == "per_step_cost":
        adv = terms.per_step_cost(gamma, t_max)
        u_t = per_step_cost_value(terms.vpsi_t, gamma, t_max)
        u_hat = per_step_cost_value(value_gain.to(terms.vpsi_t) + terms.vpsi_t, gamma, t_max)
        rep_adv = per_step_cost_advantage(torch.full_like(u_t, float(horizon)), u_t, u_hat, t_max)
    else:
        adv = terms.paper()
        rep_adv = value_gain.to(terms.v_t) + (terms.vpsi_t - terms.v_t)
    return torch.where(rep, torch.nan_to_num(rep_adv), adv)


def label_groups(label: str, time_to_go: Tensor, subgoal: Tensor | None, bin_steps: int) -> Tensor | None:
    """The groups within which eps is taken (``[N]`` long), or None for one global eps."""
    if label == "subgoal":
        if subgoal is None:
            raise ValueError("cfgrl.label=subgoal needs the subgoal of every frame (replay_subgoals).")
        return subgoal.long()
    if label == "time_to_go":
        return time_to_go_bins(time_to_go, bin_steps)
    return None


def check_label(label: str) -> str:
    if label not in LABELS:
        raise ValueError(f"Unknown cfgrl.label={label!r}; choose one of {', '.join(LABELS)} "
                         "(docs/improvement.md, 'Which windows get I = 1').")
    return label


def extraction_set_labels(value: ValueFn, dataset: EpisodeWindows, relabels: dict, label: str = "paper",
                          percentile: float = DEFAULT_PERCENTILE, bin_steps: int = 10, extraction: str = "cfgrl",
                          awr: tuple[float, float] = (1.0, 20.0), subgoal: Tensor | None = None,
                          horizon: int | None = None, batch_size: int = 256) -> ExtractionLabels:
    """Â and labels of every window ``[N]`` of ``dataset`` (D_succ ∪ D_fail, the failed windows in
    ``relabels["index"]`` where ``relabels["repaired"]`` replaced by DGAC's relabel with ``relabels["value_gain"]``).

    Every window is scored at ``horizon`` n (default H - 1, the dynamics model's ô*_{t+H-1}, the only future a
    repaired window has): real windows ``sum r[t+1..t+n] + V(o_{t+n}) - V(o_t)``, repaired ones
    ``V_psi(ô*) - V(o_t)`` (``label_advantages``). ``label`` picks Â and the groups of eps (``LABELS``;
    ``subgoal [N]`` needed for ``subgoal``); ``extraction`` "cfgrl" keeps I, "awr" the weights
    ``awr = (beta, max_weight)``. ``stats`` says what the label picks whatever the extraction.
    """
    check_label(label)
    n = max(dataset.cfg.chunk - 1, 1) if horizon is None else int(horizon)
    N = len(dataset)
    terms = window_terms(value, dataset, horizon=n, batch_size=batch_size)
    split = torch.where(dataset.ep_success[dataset.frame_episode], SPLIT_ID["success"], SPLIT_ID["fail"])
    gain = torch.zeros(N)
    if len(relabels["index"]):
        rep = relabels["repaired"].to(torch.bool)
        idx = relabels["index"][rep]
        gain[idx] = relabels["value_gain"][rep].float()
        split[idx] = SPLIT_ID["repair"]
    t_max = int(dataset.ep_len.max()) - 1  # the time limit: failed episodes run to it
    adv = label_advantages(label, terms, split == SPLIT_ID["repair"], gain, dataset.cfg.gamma, t_max, n)
    ep = dataset.frame_episode
    progress = (torch.arange(N) - dataset.ep_start[ep]) / (dataset.ep_len[ep] - 1).clamp(min=1)
    demo = torch.tensor([m.get("source") == "demo" for m in dataset.metas])[ep]
    groups = label_groups(label, terms.time_to_go, subgoal, bin_steps)
    eps = eps_rows = None
    if label == "outcome":  # what happened, not Â: successes and DGAC's accepted repairs are the improvement
        ind = ((split == SPLIT_ID["success"]) | ((split == SPLIT_ID["repair"]) & (gain > 0))).long()
    elif label == "expert":  # the demos and DGAC's gainful repairs against everything the policy did itself
        ind = ((demo & (split == SPLIT_ID["success"])) | ((split == SPLIT_ID["repair"]) & (gain > 0))).long()
    elif groups is None:
        ind, eps = improvement_indicator(adv, percentile)
    else:
        ind, eps_rows = grouped_indicator(adv, groups, percentile)
    stats = label_stats(label, adv, split, ind, demo, progress, terms.time_to_go)
    weight = awr_weights(adv, *awr) if extraction == "awr" else None
    return ExtractionLabels(label=label, advantage=adv, split=split, indicator=ind if extraction == "cfgrl" else None,
                            weight=weight, epsilon=eps, epsilon_rows=eps_rows, stats=stats)


def replay_subgoals(env, dataset: EpisodeWindows) -> Tensor:
    """The task's subgoal ``info["subgoal"]`` of every frame ``[N]`` of ``dataset``, by replaying each episode's
    actions in ``env`` from its reset seed (``meta["seed"]``; the episode format stores no per-frame subgoal).
    Raises if a replay leaves the recorded wrist states (the episode was not recorded in this env)."""
    import numpy as np

    out = torch.zeros(len(dataset), dtype=torch.long)
    wrist, action = dataset.field(keys.WRIST).numpy(), dataset.field(keys.ACTION).numpy()
    for e in range(dataset.num_episodes):
        s, T, meta = int(dataset.ep_start[e]), int(dataset.ep_len[e]), dataset.metas[e]
        obs, info = env.reset(seed=int(meta["seed"]))
        for t in range(T):
            if not np.allclose(obs[keys.WRIST], wrist[s + t], atol=1e-4):
                raise RuntimeError(f"replaying episode {e} (source {meta.get('source')!r}, seed {meta['seed']}) "
                                   f"left its recorded states at frame {t}: it was not recorded in this env.")
            out[s + t] = int(info[keys.SUBGOAL])
            if t + 1 < T:
                obs, _, _, _, info = env.step(action[s + t])
    return out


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
            keys.STEP: ds.frame_step,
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
