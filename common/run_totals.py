"""Run totals: what a run has done so far, counted from every episode that replay stored.

Both runners count here, at the replay side, so the totals are the same record in
``gspl train`` and ``gspl up`` and never fall when an actor leaves. A subgoal attempt is a
maximal run of steps pursuing the same subgoal; it succeeded when the state after its
last step reached that subgoal (the episode loop's rule, read back from the episode).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from common.wire import EpisodeMessage

WINDOW_EPISODES = 100
"""Episodes behind ``recent_success`` and ``recent_progress``."""


def subgoal_results(message: EpisodeMessage) -> list[tuple[int, bool]]:
    """(subgoal, reached) for each subgoal the episode pursued, in order."""
    episode = message.episode
    subgoals = episode.subgoals
    hits = episode.reached(subgoals)
    results: list[tuple[int, bool]] = []
    for t in range(episode.num_steps):
        last_of_run = t + 1 == episode.num_steps or subgoals[t + 1] != subgoals[t]
        if last_of_run:
            results.append((int(subgoals[t]), bool(hits[t])))
    return results


def _tally(attempts: dict[str, int], successes: dict[str, int], name: str, ok: bool) -> None:
    attempts[name] = attempts.get(name, 0) + 1
    successes[name] = successes.get(name, 0) + int(ok)


@dataclass
class RunTotals:
    """Env steps, episodes and per-goal tallies since the run began (goal names as keys)."""

    env_steps: int = 0
    episodes: int = 0
    goal_attempts: dict[str, int] = field(default_factory=dict)
    goal_successes: dict[str, int] = field(default_factory=dict)
    subgoal_attempts: dict[str, int] = field(default_factory=dict)
    subgoal_successes: dict[str, int] = field(default_factory=dict)
    recent_success: deque[float] = field(default_factory=lambda: deque(maxlen=WINDOW_EPISODES))
    recent_progress: deque[float] = field(default_factory=lambda: deque(maxlen=WINDOW_EPISODES))

    def count(self, message: EpisodeMessage, name: Callable[[int], str]) -> None:
        """Count one stored episode; ``name`` maps a structure index to its name."""
        episode = message.episode
        self.env_steps += episode.num_steps
        self.episodes += 1
        success = episode.success()
        _tally(self.goal_attempts, self.goal_successes, name(episode.end_goal), success)
        for subgoal, reached in subgoal_results(message):
            _tally(self.subgoal_attempts, self.subgoal_successes, name(subgoal), reached)
        self.recent_success.append(float(success))
        self.recent_progress.append(float(message.progress))

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able values (for the totals file replay keeps beside its segments)."""
        return {
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "goal_attempts": dict(self.goal_attempts),
            "goal_successes": dict(self.goal_successes),
            "subgoal_attempts": dict(self.subgoal_attempts),
            "subgoal_successes": dict(self.subgoal_successes),
            "recent_success": list(self.recent_success),
            "recent_progress": list(self.recent_progress),
        }

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> RunTotals:
        """The inverse of ``to_dict``; raises ValueError naming a bad field."""
        totals = cls()
        for key in ("env_steps", "episodes"):
            value = doc.get(key)
            if type(value) is not int or value < 0:
                raise ValueError(f"run totals: {key} must be an int >= 0, got {value!r}")
            setattr(totals, key, value)
        for key in ("goal_attempts", "goal_successes", "subgoal_attempts", "subgoal_successes"):
            counts = doc.get(key)
            if not isinstance(counts, dict) or not all(
                isinstance(k, str) and type(v) is int and v >= 0 for k, v in counts.items()
            ):
                raise ValueError(f"run totals: {key} must map names to ints >= 0")
            setattr(totals, key, dict(counts))
        for key in ("recent_success", "recent_progress"):
            values = doc.get(key)
            if not isinstance(values, list) or not all(
                isinstance(v, int | float) and 0.0 <= v <= 1.0 for v in values
            ):
                raise ValueError(f"run totals: {key} must be a list of fractions")
            getattr(totals, key).extend(float(v) for v in values)
        return totals

    def mean_success(self) -> float | None:
        """Success over the last ``WINDOW_EPISODES`` episodes (None before any)."""
        return sum(self.recent_success) / len(self.recent_success) if self.recent_success else None

    def mean_progress(self) -> float | None:
        """Progress over the last ``WINDOW_EPISODES`` episodes (None before any)."""
        if not self.recent_progress:
            return None
        return sum(self.recent_progress) / len(self.recent_progress)
