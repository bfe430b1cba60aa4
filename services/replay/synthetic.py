"""Synthetic episodes for tests and benchmarks of replay and learning (no simulator).

The abstract states follow the goal graph: steps alternate pick and place, each place
moves the structure to a random child (or leaves it, a failed place), and the subgoal
of every step is the child the place was aiming for. Images are random noise.
"""

from __future__ import annotations

import numpy as np

from common.episode import HEIGHTMAP_SIZE, IN_HAND_SIZE, Episode
from common.goal_graph import GoalGraph


def synthetic_episode(
    rng: np.random.Generator, graph: GoalGraph, num_steps: int, end_goal: int | None = None
) -> Episode:
    """A valid episode of ``num_steps`` steps (>= 1) towards ``end_goal`` (random if None)."""
    if num_steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps}")
    goal = int(rng.choice(graph.end_goals())) if end_goal is None else end_goal
    n = num_steps + 1
    structures = np.zeros(n, dtype=np.int16)
    subgoals = np.zeros(num_steps, dtype=np.int16)
    current, aim = graph.root, graph.root
    for t in range(num_steps):
        if t % 2 == 0:
            kids = graph.children(current)
            aim = int(rng.choice(kids)) if kids else current
        elif rng.random() < 0.5:
            current = aim
        structures[t + 1] = current
        subgoals[t] = aim
    return Episode(
        end_goal=goal,
        heightmaps=rng.integers(0, 256, (n, HEIGHTMAP_SIZE, HEIGHTMAP_SIZE), dtype=np.uint8),
        in_hands=rng.integers(0, 256, (n, IN_HAND_SIZE, IN_HAND_SIZE), dtype=np.uint8),
        holding=np.arange(n) % 2 == 1,
        structures=structures,
        flags=np.zeros(n, dtype=bool),
        left_workspace=np.zeros(n, dtype=bool),
        actions=rng.integers(0, HEIGHTMAP_SIZE, (num_steps, 2)).astype(np.int16),
        subgoals=subgoals,
    )
