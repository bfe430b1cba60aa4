"""Neighbor replay: UVFA whose replay relabels a step, with probability p (0.8), to a
node on the goal graph's path from the step's abstract state to the end goal, drawn
uniformly (the goal itself included). A step whose state has no path to the end goal
(a wrong block, clutter) keeps its end goal."""

from __future__ import annotations

import numpy as np

from common.episode import Episode
from common.goal_graph import AbstractState
from services.methods.base import Method
from services.planner.search import NoPathError


class Neighbor(Method):
    """Relabelling to nearby structures on the planned path."""

    name = "neighbor"

    def label(self, episode: Episode, t: int, rng: np.random.Generator) -> int:
        """With probability ``relabel_prob`` a uniform node of the plan from state ``t`` to
        the end goal; else (or without a plan) the end goal."""
        end_goal = int(episode.end_goal)
        if rng.random() >= self.relabel_prob:
            return end_goal
        state = AbstractState(int(episode.structures[t]), bool(episode.flags[t]))
        try:
            path = self.planner.plan(state, end_goal)
        except NoPathError:
            return end_goal
        return int(path[int(rng.integers(len(path)))]) if path else end_goal
