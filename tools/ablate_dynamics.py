"""Train the dynamics model f alone on a corpus under one or more settings and print its held-out figures.

Each ``--set`` is one configuration, a comma-separated list of ``dynamics.KEY=VALUE`` overrides of the model
preset (``relative_actions``, ``tau_zero_prob``, ``tau_dist``, ``visual_weight``, ...), or ``paper`` for the
paper's conditioning (``relative_actions=false,tau_zero_prob=0``); ``--no-effector`` also trains on the world
state without the effector's token and points (the world state before they were added). Every
configuration starts from the same initialization and sees the same batches; the figures are those of
``eval.pretrain_metrics.dynamics_metrics`` (object points at t+H-1, DGAC's one-step prediction):

    python tools/ablate_dynamics.py DATA --steps 1500 --set relative_actions=true --set paper [--no-effector]

``--baseline-steps N`` fits the per-object MLP baseline (``eval.dynamics_baselines``) once on the train set
and reports its ``per_object_error`` beside copy-last for every configuration.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time

import torch
import yaml
from tensordict import TensorDict

from dgacrl import keys


def _parse(spec: str) -> dict:
    """``"paper"`` or ``"k=v,k2=v2"`` -> overrides of the dynamics config (values parsed as YAML scalars)."""
    if spec == "paper":
        return {"relative_actions": False, "tau_zero_prob": 0.0}
    out = {}
    for item in filter(None, spec.split(",")):
        key, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set {spec!r}: expected KEY=VALUE entries, e.g. relative_actions=false")
        out[key.strip()] = yaml.safe_load(value)
    return out


class WithoutEffector(torch.utils.data.Dataset):
    """Windows of ``base`` with the effector's tokens and points removed (``--no-effector``)."""

    def __init__(self, base, hands: int, n_points: int):
        self.base, self.hands, self.n_points = base, hands, n_points
        self.cfg, self.ep_len = base.cfg, base.ep_len
        self.frames = TensorDict({keys.TOKENS: base.frames[keys.TOKENS][:, :-hands]}, batch_size=base.frames.batch_size)

    def __len__(self) -> int:
        return len(self.base)

    def __getitems__(self, idx) -> TensorDict:
        td = self.base.__getitems__(idx)
        E, n = self.hands, self.n_points
        for key in (keys.HIST_TOKENS, keys.HIST_TOKEN_MASK, keys.TOKENS, keys.TOKEN_MASK, keys.FUTURE_TOKENS):
            td[key] = td[key][..., :-E, :] if td[key].dtype.is_floating_point else td[key][..., :-E]
        for key in (keys.POINTS, keys.POINT_VISIBLE, keys.FUTURE_POINTS):
            td[key] = td[key][:, :-n]
        nxt = td[keys.NEXT]
        for key in (keys.TOKENS, keys.TOKEN_MASK):
            nxt[key] = nxt[key][..., :-E, :] if nxt[key].dtype.is_floating_point else nxt[key][..., :-E]
        for key in (keys.POINTS, keys.POINT_VISIBLE):
            nxt[key] = nxt[key][:, :-n]
        return td


def main(argv=None) -> None:
    from dgacrl.config import TrainerSchema
    from dgacrl.data.episode import list_episodes, split_episodes
    from dgacrl.data.windows import EpisodeWindows
    from dgacrl.eval.pretrain_metrics import dynamics_metrics
    from dgacrl.models.config import load_model_config
    from dgacrl.models.factory import fit_normalizers, make_models
    from dgacrl.train.factory import window_config
    from dgacrl.train.fit import fit
    from dgacrl.train.module import LossWeights
    from dgacrl.world_state import EFFECTOR_POINTS, effector_point_count

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("data", help="an episode directory (dgacrl record-human out=...)")
    ap.add_argument("--set", action="append", default=None, help="dynamics overrides, e.g. relative_actions=false")
    ap.add_argument("--model", default="cpu", help="model preset (src/dgacrl/conf/model/)")
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--no-effector", action="store_true")
    ap.add_argument("--windows", type=int, default=512, help="held-out windows for the figures")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default=None, help="write the figures as JSON")
    ap.add_argument("--baseline-steps", type=int, default=0, help="fit the per-object baseline (0: none)")
    ap.add_argument("--init", default=None, help="continue training the f of this bundle (its config; no --set)")
    ap.add_argument("--save", default=None, help="write the bundle with the trained f (with --init), e.g. for "
                                                  "`dgacrl probe bundle=...`")
    args = ap.parse_args(argv)
    if args.save and not args.init:
        raise SystemExit("--save needs --init (a bundle whose policy and value complete the saved one)")
    if args.init and args.set:
        raise SystemExit("--init continues the bundle's own configuration; drop --set")
    torch.set_num_threads(args.threads)
    train, val = split_episodes(list_episodes(args.data), 0.1, 0)
    base = load_model_config(args.model)
    window = window_config(base)
    init = None
    if args.init:
        from dgacrl.train.bundle import load_bundle

        init = load_bundle(args.init)
        window = init[1]["window"]
    train_set = EpisodeWindows(train, window, None if init is None else init[1]["vocab"])
    val_set = EpisodeWindows(val, window, train_set.vocab)
    vocab_size = len(train_set.vocab)
    n_eff = effector_point_count(train_set.frames[keys.TOKENS][0])
    hands = n_eff // EFFECTOR_POINTS
    if args.no_effector:
        if not hands:
            raise SystemExit("--no-effector: the corpus has no effector tokens")
        train_set, val_set = WithoutEffector(train_set, hands, n_eff), WithoutEffector(val_set, hands, n_eff)
    probe = train_set.__getitems__(torch.arange(2))
    from dgacrl.models.config import DataShapes

    shapes = DataShapes.from_batch(probe, vocab_size=vocab_size)
    baseline = None
    if args.baseline_steps > 0:
        from dgacrl.eval.dynamics_baselines import fit_per_object_baseline

        baseline = fit_per_object_baseline(train_set, steps=args.baseline_steps, threads=None)
    results = []
    for spec in ["init"] if init else args.set or ["relative_actions=true"]:
        if init:
            overrides, (models, info) = {}, init
            mc = info["config"]
        else:
            overrides = _parse(spec)
            mc = load_model_config(args.model, {"dynamics": overrides}).with_shapes(
                token_dim=shapes.token_dim, max_tokens=shapes.max_tokens, n_points=shapes.n_points,
                vocab_size=shapes.vocab_size)
            torch.manual_seed(0)
            models = make_models(mc)
            g = torch.Generator().manual_seed(0)
            fit_normalizers(models, train_set.__getitems__(torch.randperm(len(train_set), generator=g)[:4096]))
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory() as out:
            fit(models, train_set, LossWeights(0, 1, 0), args.steps, out,
                TrainerSchema(max_steps=args.steps, batch_size=32, val_every=10**6, checkpoint_every=10**6),
                resume=False, seed=0)
        seconds = time.perf_counter() - t0
        models.eval()
        if args.save:
            from dgacrl.train.bundle import save_bundle

            save_bundle(args.save, models, mc, window, train_set.vocab, extra={"stage": f"ablate_dynamics +{args.steps}"})
        m = dynamics_metrics(models["dynamics"], val_set, max_windows=args.windows, baseline=baseline)
        row = {"set": spec, "overrides": overrides, "effector": not args.no_effector, "steps": args.steps,
               "seconds": seconds, "metrics": m}
        results.append(row)
        mv = m["moving"]
        print(f"[{spec}{' no-effector' if args.no_effector else ''}] {args.steps} steps, {seconds:.0f} s | "
              f"all: f {m['model_error'] * 100:.2f} cm, other chunk {m['shuffled_action_error'] * 100:.2f}, "
              f"copy-last {m['copy_last_error'] * 100:.2f} | moving ({mv['windows']}): f {mv['model_error'] * 100:.2f}"
              f", other chunk {mv['shuffled_action_error'] * 100:.2f}, copy-last {mv['copy_last_error'] * 100:.2f} "
              f"(f/copy-last {mv['model_error'] / mv['copy_last_error']:.2f}, other/f "
              f"{mv['shuffled_action_error'] / mv['model_error']:.2f})"
              + (f" | per-object baseline: all {m['per_object_error'] * 100:.2f}, moving "
                 f"{mv['per_object_error'] * 100:.2f}" if baseline is not None else ""), flush=True)
    if args.out:
        with open(args.out, "w") as f:
            json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
