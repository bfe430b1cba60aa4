"""Hand-made episodes for the method tests: a walk through named structures."""

from __future__ import annotations

import numpy as np

from common.episode import Episode
from common.goal_graph import GoalGraph


def handmade_episode(
    graph: GoalGraph,
    names: list[str],
    holding: list[bool],
    subgoals: list[str],
    end_goal: int,
    flags: list[bool] | None = None,
    left: list[bool] | None = None,
) -> Episode:
    """An episode through the named structures (one per observation) pursuing the named
    subgoals (one per step), with blank images and actions."""
    n = len(names)
    return Episode(
        end_goal=end_goal,
        heightmaps=np.zeros((n, 90, 90), np.uint8),
        in_hands=np.zeros((n, 24, 24), np.uint8),
        holding=np.array(holding),
        structures=np.array([graph.index(s) for s in names], np.int16),
        flags=np.array(flags or [False] * n),
        left_workspace=np.array(left or [False] * n),
        actions=np.zeros((n - 1, 2), np.int16),
        subgoals=np.array([graph.index(s) for s in subgoals], np.int16),
    )
