"""Shaped reward: UVFA (conditioned on the end goal, no relabelling) rewarded along the
plan made at the episode's start, [s_1 .. s_N = end goal] from the first observed state:
a step that leaves the state at s_i (unflagged, hand empty, nothing out of the
workspace) earns +i, any other step 0; reaching s_N is terminal. Trained with gamma 0.9
(``common.config.METHOD_DEFAULTS``)."""

from __future__ import annotations

from common.episode import Episode
from common.goal_graph import AbstractState, GoalGraph
from services.methods.base import Method, reached_at
from services.planner.search import NoPathError


class Shaped(Method):
    """Reward shaped by the index of the planned subgoal reached."""

    name = "shaped"

    def __init__(self, graph: GoalGraph, relabel_prob: float = 0.0) -> None:
        super().__init__(graph, relabel_prob)
        self._plans: dict[tuple[AbstractState, int], tuple[int, ...]] = {}

    def reward(self, episode: Episode, t: int, goal: int) -> tuple[float, bool]:
        """(+i at the plan's i-th structure else 0, terminal at the goal)."""
        start = AbstractState(int(episode.structures[0]), bool(episode.flags[0]))
        path = self._plan(start, goal)
        state = int(episode.structures[t + 1])
        if state not in path or not reached_at(episode, t, state):
            return 0.0, False
        index = path.index(state) + 1
        return float(index), index == len(path)

    def _plan(self, start: AbstractState, goal: int) -> tuple[int, ...]:
        key = (start, goal)  # at most (structures x 2) x goals entries
        if key not in self._plans:
            try:
                self._plans[key] = tuple(self.planner.plan(start, goal))
            except NoPathError:
                self._plans[key] = ()
        return self._plans[key]
