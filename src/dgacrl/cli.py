"""The ``dgacrl`` command: ``dgacrl [COMMAND] [hydra overrides...]``.

Commands (each a Hydra config in ``dgacrl/conf/``; ``dgacrl help`` prints this list):
  demo             scripted expert on Box for each embodiment: success rates + rollout videos
  expert-success   expert success table over embodiments × noise levels
  record-human     record the human-video corpus (floating hand) in the on-disk episode format
  pretrain         joint pretraining of policy, dynamics and value on a corpus; metrics.json
  improve          (default) the self-improvement pipeline: human videos, pretraining, adaptation, BC, DGAC
                   iterations, evaluation; results.json, report.md
  eval             evaluate the final policy of a finished improve run on evaluation seeds
  probe            counterfactual probe of DGAC's selection: restore held-out states, execute K chunks each
"""

from __future__ import annotations

import logging
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass

import hydra
from omegaconf import DictConfig, OmegaConf

logger = logging.getLogger(__name__)

# Hydra's job logging for every command (``hydra/job_logging=dgacrl``): the console shows the messages as they are
# (``[improve] ...``); RUN_DIR/COMMAND.log (``improve.log``, ...) keeps them with time, logger and level.
JOB_LOGGING = {
    "version": 1,
    "formatters": {"console": {"format": "%(message)s"},
                   "file": {"format": "[%(asctime)s][%(name)s][%(levelname)s] - %(message)s"}},
    "handlers": {"console": {"class": "logging.StreamHandler", "formatter": "console", "stream": "ext://sys.stdout"},
                 "file": {"class": "logging.FileHandler", "formatter": "file",
                          "filename": "${hydra.runtime.output_dir}/${hydra.job.config_name}.log"}},
    "root": {"level": "INFO", "handlers": ["console", "file"]},
    "disable_existing_loggers": False,
}


@dataclass(frozen=True)
class Command:
    config_name: str
    run: Callable[[object], object]
    schema: type


def _commands() -> dict[str, Command]:
    from dgacrl.config import (DemoConfig, EvalConfig, ExpertSuccessConfig, ImproveConfig, PretrainConfig,
                               ProbeConfig, RecordHumanConfig)
    from dgacrl.eval.expert_jobs import run_demo, run_expert_success
    from dgacrl.experts.human_recorder import run_record_human
    from dgacrl.eval.probe import run_probe_command
    from dgacrl.eval.run_eval import run_eval
    from dgacrl.improve.loop import run_improve
    from dgacrl.train.pretrain import run_pretrain

    return {
        "demo": Command("demo", run_demo, DemoConfig),
        "expert-success": Command("expert_success", run_expert_success, ExpertSuccessConfig),
        "record-human": Command("record_human", run_record_human, RecordHumanConfig),
        "pretrain": Command("pretrain", run_pretrain, PretrainConfig),
        "improve": Command("improve", run_improve, ImproveConfig),
        "eval": Command("eval", run_eval, EvalConfig),
        "probe": Command("probe", run_probe_command, ProbeConfig),
    }


def conf_dir() -> str:
    """The Hydra config directory: ``$DGACRL_CONF`` or the package's own ``dgacrl/conf/`` (installed with it)."""
    path = os.environ.get("DGACRL_CONF") or os.path.join(os.path.dirname(__file__), "conf")
    path = os.path.abspath(path)
    if not os.path.isdir(path):
        raise FileNotFoundError(
            f"Hydra config directory not found at {path}. Install dgacrl from its repository "
            "(`pip install .`) or set DGACRL_CONF to a directory laid out like src/dgacrl/conf/."
        )
    return path


def to_typed(cfg: DictConfig, schema: type):
    """Hydra config → validated dataclass instance; a required setting left out raises ``ValueError`` naming it."""
    from omegaconf.errors import MissingMandatoryValue

    try:
        obj = OmegaConf.to_object(cfg)
    except MissingMandatoryValue as err:
        key = getattr(err, "full_key", None) or str(err)
        raise ValueError(f"the setting {key}= is required (e.g. `{key}=DIR`); see the command's docs.") from None
    if not isinstance(obj, schema):
        obj = schema(**obj)
    return obj


def register_job_logging() -> None:
    """``JOB_LOGGING`` as the Hydra config ``hydra/job_logging=dgacrl`` (chosen by ``main`` unless the command line
    picks another, e.g. ``hydra/job_logging=default`` for Hydra's own format on the console too)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(group="hydra/job_logging", name="dgacrl", node=JOB_LOGGING, provider="dgacrl")


def main(argv: list[str] | None = None) -> None:
    import torch

    from dgacrl.config import register_configs

    torch.set_num_threads(int(os.environ.get("DGACRL_THREADS", "1")))
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = _commands()
    if argv[:1] in (["help"], ["--help"], ["-h"]):  # the command's output itself: stdout, not a log message
        print(__doc__.strip() + "\n\n`dgacrl COMMAND --help` lists a command's settings (Hydra); README.md, docs/.")
        return
    no_command = not argv
    name = "improve"
    if argv and not argv[0].startswith("-") and "=" not in argv[0]:
        name = argv.pop(0)
    if name not in commands:
        raise SystemExit(f"dgacrl: unknown command {name!r}; choose one of {', '.join(commands)}.")
    cmd = commands[name]
    register_configs()
    register_job_logging()

    def _run(cfg: DictConfig) -> None:
        if no_command:
            logger.info("dgacrl: no command given, running the README's main job `dgacrl improve` on its defaults: Box "
                        "on the Franka, quick profile (record human videos, pretrain, adapt, BC on 25 demos, 2 DGAC "
                        "iterations, evaluation), about 14-16 minutes on 2 CPU cores, results in outputs/DATE/TIME/. "
                        "`dgacrl help` lists the commands.")
        try:
            cmd.run(to_typed(cfg, cmd.schema))
        except (ValueError, FileNotFoundError) as err:  # config / input errors: say what to change, no traceback
            raise SystemExit(f"dgacrl {name}: {err}") from None

    if not any(a.startswith(("hydra/job_logging=", "+hydra/job_logging=")) for a in argv):
        argv = [*argv, "hydra/job_logging=dgacrl"]  # last: argparse takes the overrides after flags like -m
    sys.argv = [f"dgacrl {name}", *argv]
    hydra.main(config_path=conf_dir(), config_name=cmd.config_name, version_base="1.3")(_run)()


if __name__ == "__main__":
    main()
