"""Held-out figures of the pretrained models (written to ``metrics.json`` by ``dgacrl pretrain``).

- dynamics: mean error (m) of the predicted object-point positions at t+H-1 given the true action chunk
  (integrated with DGAC's number of flow steps; the effector's points reported apart), vs. two
  baselines in the same run — "nothing moves" (copy the last frame) and "constant velocity" (each point
  continues its last observed velocity) — and given another window's action chunk (same noise): how much
  the prediction depends on the action at all (what DGAC's ranking of candidate chunks needs).
  With a fitted per-object baseline (``eval.dynamics_baselines``, issue 10) its error on the same windows
  and object points, ``per_object_error``: what a 3-layer MLP per object reads from the relative action.
- value: ROC-AUC of V separating late states of successful vs. failed episodes, and the Spearman
  correlation of V with (normalized) time along successful episodes.
- policy: closed-loop success on a task vs. the mean-action policy.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import torch
from scipy.stats import rankdata, spearmanr

from dgacrl import keys
from dgacrl.data.windows import EpisodeWindows, WindowConfig

if TYPE_CHECKING:
    from dgacrl.eval.dynamics_baselines import PerObjectMLP


def roc_auc(scores_pos: np.ndarray, scores_neg: np.ndarray) -> float:
    """ROC-AUC = P(score of a positive > score of a negative) (ties count one half), via ranks."""
    if len(scores_pos) == 0 or len(scores_neg) == 0:
        return float("nan")
    ranks = rankdata(np.concatenate([scores_pos, scores_neg]))
    n_pos, n_neg = len(scores_pos), len(scores_neg)
    return float((ranks[:n_pos].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


@torch.no_grad()
def dynamics_metrics(dynamics, ds: EpisodeWindows, max_windows: int = 512, seed: int = 0,
                     moving_threshold: float = 0.01, batch_size: int = 128, steps: int | None = None,
                     baseline: PerObjectMLP | None = None) -> dict:
    """Endpoint errors (m, at t+H-1) of f vs. copy-last and constant-velocity baselines on windows of ``ds``,
    and of f given the action chunk of another window of the batch (``shuffled_action_error``; same noise).
    ``baseline``: a fitted ``eval.dynamics_baselines.PerObjectMLP``, whose object-point error on the same
    windows is ``per_object_error`` (overall and ``moving``).

    The main figures are over the *object* points; ``"effector"`` has the same figures over the effector's
    points (``world_state``), whose motion is the commanded one. ``moving``: windows in which some object
    point moves more than ``moving_threshold``. ``steps``: Euler steps of f (default: DGAC's, ``DGACConfig``),
    so the figure is that of the predictions DGAC scores.
    """
    from dgacrl.dgac.transform import DGACConfig
    from dgacrl.world_state import effector_point_count

    steps = DGACConfig().dynamics_steps if steps is None else steps
    n_eff = effector_point_count(ds.field(keys.TOKENS, [0])[0])
    g = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(ds), generator=g)[:max_windows]
    rows = {"model": [], "copy": [], "cv": [], "shuf": []} | ({"per_object": []} if baseline is not None else {})
    moved = []
    for chunk in idx.split(batch_size):
        b = ds.__getitems__(chunk)
        B = b.batch_size[0]
        noise = (torch.randn(B, 1, dynamics.Lz, dynamics.D, generator=g),
                 torch.randn(B, 1, dynamics.Lp, dynamics.Hp, 3, generator=g))
        _, P_hat = dynamics.predict(b, b[keys.ACTION_CHUNK][:, None], noise=noise, steps=steps)
        _, P_shuf = dynamics.predict(b, b[keys.ACTION_CHUNK].roll(1, dims=0)[:, None], noise=noise, steps=steps)
        P_true = b[keys.FUTURE_POINTS][..., -1, :]  # [B, Lp, 3] positions at t+H-1
        last, prev = b[keys.POINTS][..., -1, :], b[keys.POINTS][..., -2, :] if b[keys.POINTS].shape[-2] > 1 \
            else b[keys.POINTS][..., -1, :]
        # frames between t and the future frame (t+H-1, clamped at the episode end)
        horizon = (torch.minimum(b[keys.STEP] + ds.cfg.chunk - 1, ds.ep_len[b[keys.EPISODE]] - 1)
                   - b[keys.STEP]).float()[:, None, None]
        for name, pred in (("model", P_hat[:, 0, ..., -1, :]), ("shuf", P_shuf[:, 0, ..., -1, :]), ("copy", last),
                           ("cv", last + horizon * (last - prev))):
            rows[name].append((pred - P_true).norm(dim=-1))  # [B, Lp]
        if baseline is not None:
            from dgacrl.eval.dynamics_baselines import per_object_errors

            rows["per_object"].append(per_object_errors(baseline, b))  # [B, Lp - n_eff] object points
        obj = slice(0, P_true.shape[1] - n_eff)
        moved.append((P_true[:, obj] - last[:, obj]).norm(dim=-1).max(-1).values > moving_threshold)
    err = {k: torch.cat(v) for k, v in rows.items()}
    mv = torch.cat(moved)
    Lp = err["model"].shape[1]

    def summary(mask, cols, per_object=False):
        po = {"per_object_error": float("nan")} if per_object else {}
        if mask.sum() == 0 or cols.stop - cols.start == 0:
            return {"model_error": float("nan"), "copy_last_error": float("nan"),
                    "constant_velocity_error": float("nan"), "shuffled_action_error": float("nan"), **po,
                    "windows": 0}
        me, ce, ve, se = (float(err[k][mask][:, cols].mean()) for k in ("model", "copy", "cv", "shuf"))
        if per_object:
            po["per_object_error"] = float(err["per_object"][mask][:, cols].mean())
        best = min(ce, ve)
        return {"model_error": me, "copy_last_error": ce, **po, "constant_velocity_error": ve,
                "improvement_over_best_baseline": 1.0 - me / best if best > 0 else float("nan"),
                "shuffled_action_error": se, "windows": int(mask.sum())}

    obj, eff = slice(0, Lp - n_eff), slice(Lp - n_eff, Lp)
    out = summary(torch.ones_like(mv), obj, baseline is not None)
    out["moving"] = summary(mv, obj, baseline is not None)
    out["effector"] = summary(torch.ones_like(mv), eff)
    out["flow_steps"] = int(steps)
    return out


@torch.no_grad()
def value_metrics(value, ds: EpisodeWindows, late_fraction: float = 0.2, batch_size: int = 256) -> dict:
    """AUC of V on late states (last ``late_fraction`` of each episode), success vs. failure, and the
    Spearman correlation of V with t/T over the frames of successful episodes."""
    V = torch.cat([value(ds.__getitems__(i)) for i in torch.arange(len(ds)).split(batch_size)]).cpu().numpy()
    ep = ds.frame_episode.numpy()
    t = ds.frame_step.numpy()
    T = ds.ep_len[ds.frame_episode].numpy()
    late = t >= (1 - late_fraction) * (T - 1)
    succ = ds.ep_success.numpy()[ep]
    auc = roc_auc(V[late & succ], V[late & ~succ])
    rho = spearmanr(V[succ], (t / np.maximum(T - 1, 1))[succ]).statistic if succ.any() else float("nan")
    return {"auc": auc, "spearman": float(rho), "late_states_success": int((late & succ).sum()),
            "late_states_failure": int((late & ~succ).sum())}


def policy_metrics(policy, window: WindowConfig, instruction_id: int, mean_action: np.ndarray,
                   task: str = "box", embodiment: str = "hand", episodes: int = 50, seed: int = 10_000,
                   progress=None) -> dict:
    """Closed-loop success of ``policy`` and of the mean-action policy on ``task``/``embodiment``."""
    from dgacrl.envs import make_env
    from dgacrl.eval.policy_actor import ConstantActor, PolicyActor
    from dgacrl.eval.rollout import evaluate

    env = make_env(task, embodiment, obs={"history": window.history})
    actor = PolicyActor(policy, window, instruction_id, seed=seed)
    stats = evaluate(env, actor.act, episodes, seed, reset=actor.reset, progress=progress)
    mean = ConstantActor(mean_action)
    mstats = evaluate(env, mean.act, episodes, seed, reset=mean.reset)
    env.close()
    return {"success_rate": stats.success_rate, "ci95": list(stats.ci95),
            "mean_action_success_rate": mstats.success_rate, "episodes": episodes, "task": task,
            "embodiment": embodiment, "first_seed": seed}
