"""``dgacrl eval run=DIR episodes=K seed=S``: evaluate the final policy of a finished improve run."""

from __future__ import annotations

import json
import logging
from pathlib import Path

from dgacrl.config import EvalConfig
from dgacrl.improve.run_files import read_json

logger = logging.getLogger(__name__)


def run_eval(cfg: EvalConfig) -> dict:
    from dgacrl.improve.loop import evaluate_policy
    from dgacrl.train.bundle import load_bundle

    import torch

    cfg.validate()
    torch.set_num_threads(cfg.threads)
    run = Path(cfg.run)
    results = read_json(run / "results.json", f"run={cfg.run!r} must be a finished `dgacrl improve` run directory "
                                               "(its results.json is written last); finish or re-run it.")
    models, info = load_bundle(run / "final_policy.pt")
    guidance = float(info["extra"].get("guidance", results["final"].get("guidance", 1.0)))

    class _Cfg:  # the bits of ImproveConfig evaluate_policy reads: the run's own task, robot and execute
        task, robot, execute, workers = results["task"], results["robot"], results.get("execute"), cfg.workers

    ev = evaluate_policy(_Cfg, models, info, cfg.episodes, cfg.seed, guidance, f"eval {run.name}")
    out = {"success_rate": ev["success_rate"], "ci95": ev["ci95"], "episodes": ev["episodes"], "seed": cfg.seed,
           "successes": ev["successes"], "invalid": ev["invalid"], "guidance": guidance,
           "execute": results.get("execute")}
    (run / f"eval_{cfg.seed}.json").write_text(json.dumps(out, indent=2))
    lo, hi = ev["ci95"]
    logger.info(f"[eval] {results['method']} on {results['task']}/{results['robot']}: success {ev['successes']}/"
                f"{ev['episodes']} = {ev['success_rate']:.0%} (95% CI {lo:.0%}-{hi:.0%}); seeds {cfg.seed}.."
                f"{cfg.seed + cfg.episodes - 1}; {run / f'eval_{cfg.seed}.json'}")
    return out
