"""Mean and standard deviation over seeds."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass


@dataclass(frozen=True)
class MeanStd:
    """Mean and population standard deviation (ddof 0) of ``n`` values."""

    mean: float
    std: float
    n: int

    def as_dict(self) -> dict[str, float | int]:
        """Plain numbers for JSON."""
        return {"mean": self.mean, "std": self.std, "n": self.n}

    def percent(self) -> str:
        """E.g. ``97.5% ± 2.5 (n=2)``."""
        return f"{100 * self.mean:.1f}% ± {100 * self.std:.1f} (n={self.n})"


def mean_std(values: Sequence[float]) -> MeanStd:
    """Mean and population standard deviation; ValueError when there are none."""
    if not values:
        raise ValueError("mean_std of no values")
    mean = math.fsum(values) / len(values)
    var = math.fsum((v - mean) ** 2 for v in values) / len(values)
    return MeanStd(mean, math.sqrt(var), len(values))
