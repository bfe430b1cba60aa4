"""Sequential curriculum (after Li et al. 2020): UVFA whose training end goals are all
goal structures of at most n blocks (height <= h), n starting at 1 and raised by one
once the success rate over the last ``WINDOW`` training episodes of the level exceeds
``THRESHOLD``; levels holding no goal are skipped, and the last level is every goal of
Λ_h's heights. Each actor keeps its own level (the single-process trainer is one actor):
the trainer's checkpoint carries it, a restarted cluster actor starts again at level 1."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from typing import Any

import numpy as np

from common.goal_graph import GoalGraph
from services.methods.base import GoalSampler, Method, UniformGoals

THRESHOLD = 0.9
"""Success rate over the window above which the curriculum moves on (the paper's 90%)."""
WINDOW = 100
"""Training episodes of a level the success rate is measured over."""


class CurriculumGoals:
    """End goals of at most ``level`` blocks, the level raised as the agent masters it."""

    def __init__(
        self,
        graph: GoalGraph,
        goals: Sequence[int],
        rng: np.random.Generator,
        threshold: float = THRESHOLD,
        window: int = WINDOW,
    ) -> None:
        if not goals:
            raise ValueError("no training goals to draw from")
        self.graph, self.goals, self.rng = graph, list(goals), rng
        self.threshold, self.window = threshold, window
        self.max_level = max(graph.num_blocks(g) for g in self.goals)
        self.level = 0
        self._recent: deque[bool] = deque(maxlen=window)
        self._advance()

    def state(self) -> dict[str, Any]:
        """The level and the window's outcomes."""
        return {"level": self.level, "recent": list(self._recent)}

    def restore(self, state: dict[str, Any]) -> None:
        """Go back to a saved level and window (ValueError for one outside the goals)."""
        level = int(state["level"])
        if not 1 <= level <= self.max_level:
            raise ValueError(f"curriculum level {level} is outside 1..{self.max_level}")
        self.level = level - 1
        self._advance()
        self._recent.extend(bool(x) for x in state["recent"])

    def level_goals(self) -> list[int]:
        """The goals drawn from at the current level."""
        return [g for g in self.goals if self.graph.num_blocks(g) <= self.level]

    def draw(self) -> int:
        """One end goal of the current level."""
        return self._uniform.draw()

    def record(self, end_goal: int, success: bool) -> None:
        """Count an episode of the current level; move on once the window is mastered."""
        if self.graph.num_blocks(end_goal) > self.level:
            return  # drawn before the level changed
        self._recent.append(success)
        full = len(self._recent) == self.window
        if full and self.level < self.max_level and np.mean(self._recent) > self.threshold:
            self._advance()

    def _advance(self) -> None:
        self.level += 1
        while not self.level_goals():
            self.level += 1
        self._uniform = UniformGoals(self.level_goals(), self.rng)
        self._recent.clear()


class Curriculum(Method):
    """UVFA on a sequential curriculum of block counts."""

    name = "curriculum"

    def goal_sampler(self, goals: Sequence[int], rng: np.random.Generator) -> GoalSampler:
        """The curriculum over every goal as tall as ``goals`` (the run's training goals)."""
        height = max(self.graph.height(g) for g in goals)
        return CurriculumGoals(self.graph, self.graph.goals(height), rng)
