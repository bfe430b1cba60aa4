"""Linear schedules: the exploration rate over the run's env steps, and the like."""

from __future__ import annotations

from dataclasses import dataclass

from common.config import Config


@dataclass(frozen=True)
class LinearSchedule:
    """Linear interpolation from ``start`` to ``end`` over ``steps``, constant afterwards."""

    start: float
    end: float
    steps: int

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise ValueError(f"schedule steps must be >= 0, got {self.steps}")

    def __call__(self, step: int) -> float:
        """Value after ``step`` steps."""
        if self.steps == 0 or step >= self.steps:
            return self.end
        frac = max(step, 0) / self.steps
        return self.start + frac * (self.end - self.start)


def epsilon_schedule(cfg: Config) -> LinearSchedule:
    """Epsilon over the run's env steps, as every actor and both runners use it."""
    p = cfg.policy
    return LinearSchedule(p.eps_start, p.eps_end, p.eps_anneal_steps)
