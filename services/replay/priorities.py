"""Proportional prioritized replay over the steps of stored episodes (Schaul et al., 2016).

Every stored step has a priority ``p = (|TD error| + EPSILON) ** alpha``; a batch draws
steps with probability ``p / sum(p)`` and carries importance weights
``(N * P(i)) ** -beta`` normalised by the batch's largest. A newly stored step gets the
largest priority seen so far, so each new transition is replayed soon after it arrives.
Priorities live in one (capacity, max_steps) array, a row per episode slot; sampling is
one cumulative sum and a binary search per batch (O(capacity * max_steps)), cheap next to
a Q-network update at the sizes this project uses.
"""

from __future__ import annotations

import numpy as np

EPSILON = 1e-3
"""Added to |TD error| so that no stored step becomes unsampleable."""


class StepPriorities:
    """Priorities of the steps of ``capacity`` episode slots of at most ``max_steps`` steps."""

    def __init__(self, capacity: int, max_steps: int, alpha: float) -> None:
        if capacity < 1 or max_steps < 1:
            raise ValueError(f"need capacity and max_steps >= 1, got {capacity}, {max_steps}")
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"priority exponent must be in (0, 1], got {alpha}")
        self.capacity, self.max_steps, self.alpha = capacity, max_steps, alpha
        self._p = np.zeros((capacity, max_steps), dtype=np.float64)
        self._max = 1.0  # largest |TD error| + EPSILON seen, before the exponent

    def store(self, slot: int, num_steps: int) -> None:
        """Slot ``slot`` now holds an episode of ``num_steps`` steps, all at top priority."""
        if not 1 <= num_steps <= self.max_steps:
            raise ValueError(
                f"episode of {num_steps} steps does not fit prioritized replay "
                f"(at most {self.max_steps} steps per episode)"
            )
        row = self._p[slot]
        row[:] = 0.0
        row[:num_steps] = self._max**self.alpha

    def sample(
        self, rng: np.random.Generator, batch_size: int, beta: float
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(slots, steps, importance weights) of ``batch_size`` steps drawn by priority."""
        if not 0.0 <= beta <= 1.0:
            raise ValueError(f"importance exponent must be in [0, 1], got {beta}")
        flat = self._p.ravel()
        cdf = np.cumsum(flat)
        total = cdf[-1]
        if total <= 0.0:
            raise ValueError("cannot sample from an empty prioritized replay")
        picks = np.searchsorted(cdf, rng.random(batch_size) * total, side="right")
        picks = np.minimum(picks, flat.size - 1)
        stored = np.count_nonzero(flat)
        weights = (stored * flat[picks] / total) ** -beta
        weights /= weights.max()
        slots, steps = np.divmod(picks, self.max_steps)
        return slots, steps, weights.astype(np.float32)

    def update(self, slots: np.ndarray, steps: np.ndarray, td_errors: np.ndarray) -> None:
        """New priorities from the absolute TD errors of sampled steps. Steps whose slot has
        been refilled since (now at priority 0 past its end) are left alone."""
        raw = np.abs(np.asarray(td_errors, dtype=np.float64)) + EPSILON
        if not np.isfinite(raw).all():
            raise ValueError("TD errors must be finite to set priorities")
        live = self._p[slots, steps] > 0.0
        self._p[slots[live], steps[live]] = raw[live] ** self.alpha
        self._max = max(self._max, float(raw.max(initial=0.0)))

    def probability(self, slot: int, step: int) -> float:
        """The chance that one draw picks this step."""
        return float(self._p[slot, step] / self._p.sum())
