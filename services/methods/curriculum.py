"""Sequential curriculum (after Li et al. 2020): UVFA whose training end goals start with
the goals of one block and grow by one block per level, once the success rate over the
last ``WINDOW`` training episodes of the level exceeds ``THRESHOLD``. Levels holding no
goal are skipped; the last level is the whole goal set. Each actor keeps its own level
(the single-process trainer is one actor), starting again at level 1 when restarted."""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence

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
        """The curriculum over ``goals``."""
        return CurriculumGoals(self.graph, goals, rng)
