"""Graph search over the goal graph: full plans and the next subgoal.

Paths are shortest in one-block edges. Where several shortest paths exist, the one
through lower-indexed structures wins, which puts the left cube (``c__``) before the
right one, the canonical order of the reference. Edges only add blocks, so a goal is
unreachable from any state that is not below it in the graph (a wrong block was
placed) and from a cluttered state; the planner then raises ``NoPathError`` rather
than guessing.
"""

from __future__ import annotations

from collections import deque
from functools import lru_cache

from common.goal_graph import AbstractState, GoalGraph


class NoPathError(ValueError):
    """The goal cannot be reached from the given state by adding blocks."""


class Planner:
    """Breadth-first search from the current abstract state, cached per start node."""

    def __init__(self, graph: GoalGraph) -> None:
        self.graph = graph
        self._parents = lru_cache(maxsize=None)(self._search)

    def _search(self, start: int) -> tuple[int, ...]:
        """Parent of every node in the BFS tree rooted at ``start`` (-1: unreached or root)."""
        parents = [-1] * len(self.graph)
        seen = [False] * len(self.graph)
        seen[start] = True
        queue = deque([start])
        while queue:
            node = queue.popleft()
            for child in self.graph.children(node):
                if not seen[child]:
                    seen[child] = True
                    parents[child] = node
                    queue.append(child)
        return tuple(parents)

    def plan(self, start: AbstractState | int, goal: int) -> list[int]:
        """Subgoals from ``start`` to ``goal``, goal last and start excluded ([] if there)."""
        node = self._start_node(start, goal)
        if node == goal:
            return []
        parents = self._parents(node)
        if parents[goal] < 0:
            raise NoPathError(
                f"{self.graph.name(goal)!r} cannot be reached from {self.graph.name(node)!r}:"
                " edges only add blocks and the current structure is not part of the goal"
            )
        path = [goal]
        while parents[path[-1]] != node:
            path.append(parents[path[-1]])
        return path[::-1]

    def next_subgoal(self, start: AbstractState | int, goal: int) -> int:
        """The next structure to build on the way to ``goal`` (``goal`` itself when reached)."""
        path = self.plan(start, goal)
        return path[0] if path else goal

    def is_reachable(self, start: AbstractState | int, goal: int) -> bool:
        """True when a plan exists."""
        try:
            self.plan(start, goal)
        except NoPathError:
            return False
        return True

    def _start_node(self, start: AbstractState | int, goal: int) -> int:
        n = len(self.graph)
        if not 0 <= goal < n:
            raise ValueError(f"goal index {goal} is outside 0..{n - 1}")
        if isinstance(start, AbstractState):
            if start.flag:
                raise NoPathError(
                    f"{self.graph.name(goal)!r} cannot be reached from a cluttered platform"
                    f" (structure {self.graph.name(start.structure)!r} with the flag set)"
                )
            start = start.structure
        if not 0 <= start < n:
            raise ValueError(f"start index {start} is outside 0..{n - 1}")
        return start
