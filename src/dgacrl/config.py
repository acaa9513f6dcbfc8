"""Typed configs (Hydra ConfigStore schemas) that validate values with actionable errors."""

from __future__ import annotations

from dataclasses import dataclass, field

from hydra.core.config_store import ConfigStore


def _check_embodiments(task: str, embodiments: list[str]) -> None:
    from dgacrl.envs.registry import TASKS

    if task not in TASKS:
        raise ValueError(f"Unknown task={task!r}; choose one of {sorted(TASKS)}.")
    allowed = TASKS[task][1]
    bad = [e for e in embodiments if e not in allowed]
    if bad or not embodiments:
        raise ValueError(f"embodiments={list(embodiments)} invalid for task={task!r}; choose from {allowed}.")


@dataclass
class DemoConfig:
    """Scripted expert on a task, per embodiment: success rate + one rollout video each."""

    task: str = "box"
    embodiments: list[str] = field(default_factory=lambda: ["franka", "hand"])
    episodes: int = 20
    noise: float = 0.0
    seed: int = 1000
    video: bool = True
    out: str = "outputs/demo"

    def validate(self) -> "DemoConfig":
        _check_embodiments(self.task, self.embodiments)
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got episodes={self.episodes}.")
        if self.noise < 0:
            raise ValueError(f"noise must be >= 0, got noise={self.noise}.")
        return self


@dataclass
class ExpertSuccessConfig:
    """Expert success table over embodiments × noise levels."""

    task: str = "box"
    embodiments: list[str] = field(default_factory=lambda: ["franka", "hand"])
    noise_levels: list[float] = field(default_factory=lambda: [0.0, 0.25, 0.5, 1.0])
    episodes: int = 50
    seed: int = 0
    out: str = "outputs/expert_success"

    def validate(self) -> "ExpertSuccessConfig":
        _check_embodiments(self.task, self.embodiments)
        if self.episodes < 1:
            raise ValueError(f"episodes must be >= 1, got episodes={self.episodes}.")
        if any(n < 0 for n in self.noise_levels) or not self.noise_levels:
            raise ValueError(f"noise_levels must be a non-empty list of values >= 0, got {self.noise_levels}.")
        return self


def register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(name="demo_schema", node=DemoConfig)
    cs.store(name="expert_success_schema", node=ExpertSuccessConfig)
