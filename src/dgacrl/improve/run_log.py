"""One log of a whole ``dgacrl improve`` run on one global step: ``RUN/logs/run`` (TensorBoard and CSV).

Each training stage keeps its own Lightning logs (``RUN/bc/logs``, ``RUN/iterK/{finetune,crossfit/fold*,
policy}/logs``), whose steps restart at 0. The run log lays them end to end in the order they ran, on one
global step (the optimizer steps of the run so far), and adds at the end of each stage what the stage
measured — its evaluation's success rate with the 95% Wilson interval, an iteration's rollout successes,
DGAC's counts and the advantage labels' I = 1 share:

| tag | value |
|---|---|
| ``STAGE/TRAINING/METRIC`` | a training's logged metrics (``bc/bc/train/loss``, ``iter1/policy/train/loss``, ...) |
| ``success/STAGE``, ``success/STAGE_lo``, ``success/STAGE_hi`` | evaluation success rate and its 95% interval |
| ``rollouts/success``, ``dgac/failed_states``, ``dgac/recoverable``, ``dgac/repaired``, ``labels/positive_share`` | per iteration |

``write_run_log`` rebuilds the whole log from ``stages.json`` and the stages' CSV logs, so it is the same
after a resume as after an uninterrupted run (the loop calls it after every stage). ``tensorboard --logdir
RUN/logs/run``.

With ``wandb=true`` (``pip install dgacrl[wandb]``) the same scalars also go to Lightning's ``WandbLogger``, offline:
one W&B run under ``RUN/logs/run/wandb`` (rebuilt with the rest; its id, kept in ``RUN/logs/wandb.id``, stays
the same), uploaded when wanted with ``wandb sync RUN/logs/run/wandb/latest-run``.
"""

from __future__ import annotations

import csv
import math
import re
import shutil
import uuid
from pathlib import Path

#: the trainings of an iteration, in the order they run (crossfit folds before the extraction)
ITERATION_TRAININGS = ("finetune", "crossfit/fold*", "policy")
RUN_LOG = Path("logs") / "run"
WANDB_MISSING = ("wandb=true logs the run to Weights & Biases, but the wandb package is not installed: "
                 "pip install dgacrl[wandb] (or pip install wandb), or leave wandb=false.")


def require_wandb() -> None:
    """``ValueError`` (what to install) where the ``wandb`` package is missing; for ``ImproveConfig.validate``."""
    try:
        import wandb  # noqa: F401
    except ImportError:
        raise ValueError(WANDB_MISSING) from None


def wandb_logger(out: Path, log_dir: Path):
    """Lightning's ``WandbLogger`` for the run log: offline (nothing leaves the machine until ``wandb sync``), in
    ``log_dir/wandb``, under the run's own id (``out/logs/wandb.id``, made once) and named after the run directory."""
    require_wandb()
    import wandb
    from lightning.pytorch.loggers import WandbLogger

    id_file = out / "logs" / "wandb.id"
    if not id_file.is_file():
        id_file.parent.mkdir(parents=True, exist_ok=True)
        id_file.write_text(uuid.uuid4().hex[:12])
    log_dir.mkdir(parents=True, exist_ok=True)
    return WandbLogger(name=out.absolute().name, save_dir=str(log_dir), id=id_file.read_text().strip(),
                       project="dgacrl", offline=True,
                       settings=wandb.Settings(x_disable_stats=True, console="off", silent=True))


def stage_order(done: dict) -> list[str]:
    """The finished stages of ``stages.json`` → ``done`` in the order a run makes them (bc, iter1, iter2, ..., final)."""
    iters = sorted((n for n in done if re.fullmatch(r"iter\d+", n)), key=lambda n: int(n[4:]))
    return [n for n in ("bc",) if n in done] + iters + [n for n in ("final",) if n in done]


def training_dirs(out: Path, stage: str) -> list[tuple[str, Path]]:
    """``[(name, dir)]`` of the trainings of ``stage`` that left a CSV log, in the order they ran."""
    if stage == "bc":
        patterns = [("bc", "bc")]
    elif stage.startswith("iter"):
        patterns = [(p.split("/")[0], f"{stage}/{p}") for p in ITERATION_TRAININGS]
    else:
        return []
    found = []
    for name, pattern in patterns:
        for d in sorted(out.glob(pattern)):
            if list((d / "logs" / "csv").glob("version_*/metrics.csv")):
                found.append((name if d.name == name else f"{name}/{d.name}", d))
    return found


def read_metrics(train_dir: Path) -> list[tuple[int, dict[str, float]]]:
    """``[(step, {metric: value})]`` of a training's Lightning CSV log (its last version; empty cells skipped)."""
    path = sorted((train_dir / "logs" / "csv").glob("version_*/metrics.csv"),
                  key=lambda p: int(p.parent.name.split("_")[-1]))[-1]
    rows = []
    with path.open(newline="") as fh:
        for row in csv.DictReader(fh):
            step = row.pop("step", "")
            row.pop("epoch", None)
            values = {k: float(v) for k, v in row.items() if v not in ("", None)}
            if step != "" and values:
                rows.append((int(float(step)), values))
    return rows


def stage_metrics(stage: str, result: dict) -> dict[str, float]:
    """What a finished stage measured (``stages.json`` entry ``result``) as scalars."""
    from dgacrl.eval.stats import wilson_interval

    m: dict[str, float] = {}
    if "successes" in result and result.get("episodes"):
        lo, hi = result.get("ci95") or wilson_interval(result["successes"], result["episodes"])
        m.update({f"success/{stage}": result["successes"] / result["episodes"], f"success/{stage}_lo": lo,
                  f"success/{stage}_hi": hi})
    ro = result.get("rollouts")
    if isinstance(ro, dict) and ro.get("episodes"):
        m["rollouts/success"] = ro["successes"] / ro["episodes"]
    for key in ("failed_states", "recoverable", "repaired", "corrections_per_s"):
        if isinstance(result.get("dgac"), dict) and key in result["dgac"]:
            m[f"dgac/{key}"] = float(result["dgac"][key])
    labels = result.get("labels")
    if isinstance(labels, dict) and labels.get("windows"):
        m["labels/positive_share"] = labels["positive"] / labels["windows"]
    return {k: float(v) for k, v in m.items() if v is not None and math.isfinite(float(v))}


def write_run_log(out: Path, done: dict, wandb: bool = False) -> Path:
    """(Re)write ``out/logs/run`` from the finished stages ``done`` (``stages.json``) and their trainings' CSV logs;
    returns the log directory. Nothing else of the run is touched. ``wandb``: the same scalars to an offline W&B run
    too (``wandb_logger``)."""
    from lightning.pytorch.loggers import CSVLogger, TensorBoardLogger

    out = Path(out)
    log_dir = out / RUN_LOG
    if log_dir.exists():
        shutil.rmtree(log_dir)
    loggers = [TensorBoardLogger(str(log_dir.parent), name=log_dir.name, version="tensorboard", default_hp_metric=False),
               CSVLogger(str(log_dir.parent), name=log_dir.name, version="csv")]
    if wandb:
        loggers.append(wandb_logger(out, log_dir))
    step = 0
    for stage in stage_order(done):
        for name, d in training_dirs(out, stage):
            rows = read_metrics(d)
            for s, values in rows:
                for lg in loggers:
                    lg.log_metrics({f"{stage}/{name}/{k}": v for k, v in values.items()}, step=step + s)
            step += (max(s for s, _ in rows) + 1) if rows else 0
        metrics = stage_metrics(stage, done[stage])
        if metrics:
            for lg in loggers:
                lg.log_metrics(metrics, step=step)
    for lg in loggers:
        lg.save()
        lg.finalize("success")
    if wandb:
        loggers[-1].experiment.finish()  # writes the offline run out; the next rebuild starts a new one
    return log_dir
