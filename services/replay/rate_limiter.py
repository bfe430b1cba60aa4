"""Samples-per-insert rate limiter (after Reverb's SampleToInsertRatio); pure logic.

Counts are transitions: an inserted episode of k steps adds k to the inserted count,
a sampled batch of n transitions adds n to the sampled count. With

- ``spi`` the target sampled transitions per inserted transition
  (``replay.samples_per_insert`` = batch_size * updates_per_env_step when derived),
- ``min_size`` the steps that must be stored before any sampling (``learning_starts``),
- ``I`` = inserted steps beyond the minimum size, ``max(0, inserted - min_size)``,
- ``S`` = transitions sampled so far,

the rule is:

- a sample of n transitions is allowed iff ``inserted >= min_size`` and
  ``S + n <= spi * I + max(sample_slack, n)`` (``sample_slack`` is the batch size, so
  the learner can draw one batch as soon as the minimum is met);
- an insert is allowed iff ``S >= spi * (I - insert_slack)``, so actors may run
  ``insert_slack`` steps ahead of the learner before they are slowed.

The error buffer is absolute, as in Reverb: ``S`` stays within ``spi * insert_slack``
below and ``sample_slack`` above ``spi * I`` whichever side is the bottleneck, so the
measured ratio ``S / I`` converges to ``spi``. (A band relative to ``I`` would let the
ratio settle anywhere in it: the slower side then sits at its edge for good.)

Neither side can block the other for good: when inserting is refused,
``S < spi * I - spi * insert_slack <= spi * I`` so a batch can be sampled; when a batch is
refused, ``S > spi * I >= spi * (I - insert_slack)`` so an episode can be inserted.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class LimiterState:
    """The counters and figures a status report shows."""

    inserted: int
    sampled: int
    beyond_min: int
    samples_per_insert: float


class SampleToInsertRatio:
    """Keeps sampled/inserted transitions near ``spi`` once ``min_size`` steps are in."""

    def __init__(
        self,
        spi: float,
        min_size: int,
        sample_slack: int,
        insert_slack: int,
    ) -> None:
        if spi <= 0:
            raise ValueError(f"samples_per_insert must be > 0, got {spi}")
        if min_size < 0:
            raise ValueError(f"min_size must be >= 0, got {min_size}")
        if sample_slack < 1:
            raise ValueError(f"sample_slack must be >= 1, got {sample_slack}")
        if insert_slack < 0:
            raise ValueError(f"insert_slack must be >= 0, got {insert_slack}")
        self.spi = spi
        self.min_size = min_size
        self.sample_slack = sample_slack
        self.insert_slack = insert_slack
        self.inserted = 0
        self.sampled = 0

    @property
    def beyond_min(self) -> int:
        """Inserted steps beyond the minimum size (I)."""
        return max(0, self.inserted - self.min_size)

    def can_insert(self) -> bool:
        """True when actors may insert another episode."""
        return self.sampled >= self.spi * (self.beyond_min - self.insert_slack)

    def can_sample(self, n: int) -> bool:
        """True when a batch of ``n`` transitions may be sampled."""
        if n < 1:
            raise ValueError(f"a sample must hold >= 1 transition, got {n}")
        if self.inserted < self.min_size:
            return False
        high = self.spi * self.beyond_min + max(self.sample_slack, n)
        return self.sampled + n <= high

    def insert(self, steps: int) -> None:
        """Count an inserted episode of ``steps`` transitions."""
        if steps < 0:
            raise ValueError(f"inserted steps must be >= 0, got {steps}")
        self.inserted += steps

    def sample(self, n: int) -> None:
        """Count a sampled batch of ``n`` transitions."""
        if n < 0:
            raise ValueError(f"sampled transitions must be >= 0, got {n}")
        self.sampled += n

    def fill(self, steps: int) -> None:
        """Count restored steps towards the minimum size only: restored data lets sampling
        start at once but grants no sampling credit beyond it."""
        if steps < 0:
            raise ValueError(f"restored steps must be >= 0, got {steps}")
        self.inserted = max(self.inserted, min(self.inserted + steps, self.min_size))

    def rebase(self, inserted: int, sampled: int) -> None:
        """Take up a run's counts again (a replay restarted within a run): the steps the
        run inserted and the transitions its learner trained on."""
        if inserted < 0 or sampled < 0:
            raise ValueError(f"counts must be >= 0, got {inserted}, {sampled}")
        self.inserted, self.sampled = max(self.inserted, inserted), sampled

    def rollback(self, transitions: int) -> None:
        """Uncount sampled transitions the learner lost (restored from an older checkpoint),
        so it may draw them again."""
        if transitions < 0:
            raise ValueError(f"rolled back transitions must be >= 0, got {transitions}")
        self.sampled = max(0, self.sampled - transitions)

    def samples_per_insert(self) -> float:
        """Observed S / I (0 before any step beyond the minimum size)."""
        return self.sampled / self.beyond_min if self.beyond_min else 0.0

    def state(self) -> LimiterState:
        """A snapshot of the counters."""
        return LimiterState(
            self.inserted, self.sampled, self.beyond_min, round(self.samples_per_insert(), 4)
        )
