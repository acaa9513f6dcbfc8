"""Typed configs of the policy, dynamics and value models (paper Appendix "Network Architecture").

``DataShapes`` holds the sizes fixed by the data (``Lz``, ``D``, ``Lp``, ``H'``, ``H``, language); each model
config carries one, and ``ModelsConfig`` keeps the three consistent. ``D``, ``Lz`` and ``Lp`` default to the
simulator's observation (object tokens, ``envs/observation.py``); for other data take them from a batch
(``DataShapes.from_batch``) instead of writing them into YAML. The presets ``src/dgacrl/conf/model/paper.yaml`` and
``src/dgacrl/conf/model/cpu.yaml`` give the architecture; ``load_model_config`` reads one and validates it.

Every ``__post_init__`` fails with a message that says how to fix the value.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from dgacrl import keys
from dgacrl.geometry import ACTION_DIM

TAU_DISTS = ("uniform", "logit_normal", "beta")


def _positive(name: str, value: int, hint: str = "") -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {name}={value!r}{'; ' + hint if hint else ''}")


@dataclass
class DataShapes:
    """Sizes fixed by the data (paper Sec. "Embodiment-Agnostic Representations").

    Defaults are the simulator's: ``token_dim`` D = ``envs.observation.TOKEN_DIM`` (object tokens),
    ``max_tokens`` Lz and ``n_points`` Lp = ``ObservationConfig`` defaults (a test pins them). ``history`` H'
    and ``chunk`` H are the paper's hyperparameters (15 and 30). ``vocab_size`` > 0 enables the learned
    instruction embedding (``instruction_id``), ``lang_dim`` > 0 a projected sentence embedding (``lang``).
    """

    token_dim: int = 45  # D
    max_tokens: int = 9  # Lz (8 object slots + 1 effector token)
    n_points: int = 68  # Lp (64 object points + 4 effector points)
    history: int = 15  # H'
    chunk: int = 30  # H
    vocab_size: int = 0
    lang_dim: int = 0
    action_dim: int = ACTION_DIM

    def __post_init__(self) -> None:
        _positive("token_dim", self.token_dim, "it is D, the width of one semantic token z_t[i]")
        _positive("max_tokens", self.max_tokens, "it is Lz, the number of semantic tokens per frame")
        _positive("n_points", self.n_points, "it is Lp, the number of tracked points")
        _positive("history", self.history, "it is H', the number of history frames (paper 15)")
        _positive("chunk", self.chunk, "it is H, the action chunk length (paper 30)")
        if self.vocab_size < 0 or self.lang_dim < 0:
            raise ValueError(f"Got {self.vocab_size=} and {self.lang_dim=}; use 0 to disable a language input.")
        if self.action_dim != ACTION_DIM:
            raise ValueError(f"action_dim must be {ACTION_DIM} (two hands x 10, dgacrl.geometry), "
                             f"got {self.action_dim}")

    @classmethod
    def from_batch(cls, batch: Mapping, vocab_size: int = 0) -> DataShapes:
        """Shapes of a training-window batch (``keys`` "Training windows" contract), ``lang_dim`` if present."""
        _, Hp, Lz, D = batch[keys.HIST_TOKENS].shape
        Lp = batch[keys.POINTS].shape[1]
        H = batch[keys.ACTION_CHUNK].shape[1]
        lang = batch.get(keys.LANG, None) if hasattr(batch, "get") else None
        return cls(token_dim=D, max_tokens=Lz, n_points=Lp, history=Hp, chunk=H, vocab_size=vocab_size,
                   lang_dim=0 if lang is None else int(lang.shape[-1]))


@dataclass
class TransformerConfig:
    """Transformer size shared by the three models: ``layers`` x (``heads``, ``width``, ``mlp_ratio``)."""

    shapes: DataShapes = field(default_factory=DataShapes)
    layers: int = 4
    heads: int = 4
    width: int = 128
    mlp_ratio: float = 4.0
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if isinstance(self.shapes, Mapping):  # built from a plain dict / OmegaConf container
            self.shapes = DataShapes(**self.shapes)
        _positive("layers", self.layers)
        _positive("heads", self.heads)
        _positive("width", self.width)
        if self.width % self.heads:
            lo = self.width - self.width % self.heads
            raise ValueError(f"width={self.width} is not divisible by heads={self.heads}; choose a multiple of "
                             f"heads, e.g. width={lo or self.heads} or width={lo + self.heads}.")
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio must be > 0 (paper style: 4.0), got {self.mlp_ratio=}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout=}")


def _check_flow(cfg: Any) -> None:
    _positive("flow_steps", cfg.flow_steps, "it is the number of Euler steps used by sample/predict")
    if cfg.tau_dist not in TAU_DISTS:
        raise ValueError(f"tau_dist must be one of {TAU_DISTS}, got {cfg.tau_dist=}")


def _check_patch(cfg: Any) -> None:
    _positive("points_per_token", cfg.points_per_token)
    if cfg.shapes.n_points % cfg.points_per_token:
        divs = [d for d in range(1, cfg.shapes.n_points + 1) if cfg.shapes.n_points % d == 0]
        raise ValueError(f"points_per_token={cfg.points_per_token} does not divide n_points Lp="
                         f"{cfg.shapes.n_points}; choose one of {divs}.")


@dataclass
class PolicyConfig(TransformerConfig):
    """Flow policy pi_theta: encoder over conditioning tokens, causal decoder over noisy action tokens.

    ``layers`` are decoder layers (paper 16), ``enc_layers`` the conditioning encoder's (not given in the
    paper). ``policy_history`` frames of ``hist_*`` are read (paper: 15 for human pretraining, 1 for robots).
    """

    enc_layers: int = 1
    policy_history: int = 1
    flow_steps: int = 10
    tau_dist: str = "uniform"
    #: the improvement indicator also enters as an embedding added to the flow-time embedding (DiT-style class
    #: conditioning, on every action token and the memory), besides its context token; zero-initialized, so it
    #: starts as the same function (docs/deviations.md). False: the paper's context token only.
    indicator_in_time: bool = False
    #: not in the paper: every visual token of the context also gets, MLP-embedded, the measured hands' positions
    #: relative to that token's object and the closures (as ``value.relative_effector``); zero-initialized, so a
    #: policy pretrained without it starts as the same function (models/policy.py; docs/deviations.md)
    relative_effector: bool = False

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.enc_layers, bool) or not isinstance(self.enc_layers, int) or self.enc_layers < 0:
            raise ValueError(f"enc_layers must be an integer >= 0 (0: no encoder layers), got {self.enc_layers=}")
        _positive("policy_history", self.policy_history)
        if self.policy_history > self.shapes.history:
            raise ValueError(f"policy_history={self.policy_history} exceeds history H'={self.shapes.history}: the "
                             f"policy reads the last policy_history frames of the hist_* keys, so set "
                             f"policy_history <= {self.shapes.history} (or raise shapes.history).")
        _check_flow(self)


@dataclass
class DynamicsConfig(TransformerConfig):
    """CDiT dynamics f_phi. ``points_per_token`` points' trajectories form one token (patchification);
    ``visual_weight`` multiplies the visual-token loss (paper 100).

    ``relative_actions``: each noisy future token also gets the action chunk's hand positions relative to
    that token's object (or point group) at t, and the closures — contact is then a short distance in the
    token's own input instead of something to infer from world-frame vectors in the memory (off: the
    paper's conditioning, actions only in the cross-attention memory; docs/deviations.md).
    ``tau_zero_prob``: share of training samples at flow time 0 (pure noise), the regime DGAC's one-step
    prediction (``dgac.dynamics_steps=1``) uses; 0 is the paper's plain ``tau_dist``.
    """

    points_per_token: int = 4
    visual_weight: float = 100.0
    flow_steps: int = 10
    tau_dist: str = "uniform"
    relative_actions: bool = True
    tau_zero_prob: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        _check_patch(self)
        if self.visual_weight < 0:
            raise ValueError(f"visual_weight must be >= 0 (paper 100), got {self.visual_weight=}")
        if not 0.0 <= self.tau_zero_prob <= 1.0:
            raise ValueError(f"tau_zero_prob must be in [0, 1] (a share of training samples), got {self.tau_zero_prob=}")
        _check_flow(self)


@dataclass
class ValueConfig(TransformerConfig):
    """Value V_psi: ``enc_layers`` self-attention layers over state tokens (not given in the paper), then
    ``layers`` decoder layers in which a learnable value token cross-attends to them (paper 8)."""

    enc_layers: int = 1
    points_per_token: int = 4
    gamma: float = 0.99
    td_weight: float = 0.0
    #: not in the paper: every state token also gets the measured hands' positions relative to its object
    #: (token position / point-group centroid at t) and their closures (models/value.py; docs/deviations.md)
    relative_effector: bool = False
    #: not in the paper: V reads only the last ``point_frames`` frames of the point trajectories (None: all
    #: H'); 1 = the points' current positions, no motion history (docs/deviations.md)
    point_frames: int | None = None
    #: not in the paper: weight of a second value loss on f's one-step predictions of the window's end state
    #: ``V(f(o_t, a_{t:t+H-1})) -> gamma^(T-t') r_T`` (t' = min(t+H-1, T)), so V is also trained on what DGAC
    #: asks it to score; 0: off (the paper's). Needs the dynamics model in the same training step.
    prediction_weight: float = 0.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if isinstance(self.enc_layers, bool) or not isinstance(self.enc_layers, int) or self.enc_layers < 0:
            raise ValueError(f"enc_layers must be an integer >= 0, got {self.enc_layers=}")
        _check_patch(self)
        if self.point_frames is not None and (isinstance(self.point_frames, bool) or not isinstance(self.point_frames, int)
                                              or not 1 <= self.point_frames <= self.shapes.history):
            raise ValueError(f"point_frames must be null or an integer in 1..history={self.shapes.history}, got "
                             f"{self.point_frames=}")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma must be in (0, 1], got {self.gamma=}; use the discount of value_target")
        if self.prediction_weight < 0:
            raise ValueError(f"prediction_weight must be >= 0 (0: off), got {self.prediction_weight=}")
        if self.td_weight < 0:
            raise ValueError(f"td_weight must be >= 0 (paper: 10 when deployed, 0 in pretraining), "
                             f"got {self.td_weight=}")


@dataclass
class ModelsConfig:
    """The three models with one ``shapes``: build with ``from_dict`` / ``load_model_config``."""

    shapes: DataShapes = field(default_factory=DataShapes)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    dynamics: DynamicsConfig = field(default_factory=DynamicsConfig)
    value: ValueConfig = field(default_factory=ValueConfig)

    def __post_init__(self) -> None:
        for name in ("policy", "dynamics", "value"):
            sub = getattr(self, name)
            if sub.shapes != self.shapes:
                raise ValueError(f"{name}.shapes differs from shapes ({sub.shapes} vs {self.shapes}); set the data "
                                 f"shapes once at the top level (ModelsConfig.from_dict does this).")

    @classmethod
    def from_dict(cls, d: Mapping) -> ModelsConfig:
        """``{"shapes": {...}, "policy": {...}, "dynamics": {...}, "value": {...}}`` -> validated config.

        Unknown keys raise with the list of accepted ones. Accepts OmegaConf containers.
        """
        d = _to_plain(d)
        _check_keys("model config", d, ("shapes", "policy", "dynamics", "value"))
        shapes = DataShapes(**_checked("shapes", d.get("shapes", {}), DataShapes))
        subs = {}
        for name, kind in (("policy", PolicyConfig), ("dynamics", DynamicsConfig), ("value", ValueConfig)):
            sub = _checked(name, d.get(name, {}), kind)
            if "shapes" in sub:
                raise ValueError(f"{name}.shapes is not allowed; set the data shapes once under 'shapes'.")
            subs[name] = kind(shapes=shapes, **sub)
        return cls(shapes=shapes, **subs)

    def with_shapes(self, **changes: Any) -> ModelsConfig:
        """A copy whose data shapes (all three models) have ``changes``, e.g. from ``DataShapes.from_batch``."""
        shapes = dataclasses.replace(self.shapes, **changes)
        subs = {n: dataclasses.replace(getattr(self, n), shapes=shapes) for n in ("policy", "dynamics", "value")}
        return ModelsConfig(shapes=shapes, **subs)

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for name in ("policy", "dynamics", "value"):
            d[name].pop("shapes")
        return d


def token_counts(cfg: ModelsConfig) -> dict[str, dict[str, int]]:
    """Sequence lengths per model: ``{"policy": {"context": Lc, "decoder": H, "memory": 1 + Lc}, ...}``.

    Self-attention streams cost a full transformer layer per token; memory (cross-attention key/value)
    tokens cost only their key/value projections per layer.
    """
    s, p, f, v = cfg.shapes, cfg.policy, cfg.dynamics, cfg.value
    lang = int(s.vocab_size > 0 or s.lang_dim > 0)
    n_ctx = p.policy_history * (1 + s.max_tokens) + lang + 1
    np_f, np_v = s.n_points // f.points_per_token, s.n_points // v.points_per_token
    return {
        "policy": {"context": n_ctx, "decoder": s.chunk, "memory": 1 + n_ctx},
        "dynamics": {"future": s.max_tokens + np_f, "memory": s.max_tokens + np_f + lang + s.chunk},
        "value": {"state": s.max_tokens + np_v + 1 + lang, "decoder": 1},
    }


def _to_plain(d: Any) -> dict:
    try:
        from omegaconf import DictConfig, OmegaConf

        if isinstance(d, DictConfig):
            return OmegaConf.to_container(d, resolve=True)
    except ImportError:  # pragma: no cover
        pass
    return {k: (_to_plain(v) if isinstance(v, Mapping) else v) for k, v in dict(d).items()}


def _check_keys(what: str, d: Mapping, allowed) -> None:
    bad = sorted(set(d) - set(allowed))
    if bad:
        raise ValueError(f"unknown key(s) {bad} in {what}; accepted: {sorted(allowed)}")


def _checked(name: str, d: Mapping | None, kind: type) -> dict:
    d = dict(d or {})
    _check_keys(name, d, [f.name for f in dataclasses.fields(kind)])
    return d


def model_conf_dir() -> Path:
    """``$DGACRL_CONF/model`` or the package's ``dgacrl/conf/model`` (same rule as ``dgacrl.cli.conf_dir``)."""
    root = os.environ.get("DGACRL_CONF") or Path(__file__).resolve().parents[1] / "conf"
    return Path(root) / "model"


def load_model_config(name: str | Path = "cpu", overrides: Mapping | None = None) -> ModelsConfig:
    """Read ``src/dgacrl/conf/model/{name}.yaml`` (or a YAML path), merge ``overrides`` (nested dict), validate."""
    from omegaconf import OmegaConf

    path = Path(name)
    if path.suffix not in (".yaml", ".yml"):
        path = model_conf_dir() / f"{name}.yaml"
    if not path.exists():
        presets = sorted(p.stem for p in model_conf_dir().glob("*.yaml"))
        raise FileNotFoundError(f"no model config {str(name)!r}; presets in {model_conf_dir()}: {presets}")
    cfg = OmegaConf.load(path)
    if overrides:
        cfg = OmegaConf.merge(cfg, OmegaConf.create(dict(overrides)))
    return ModelsConfig.from_dict(cfg)
