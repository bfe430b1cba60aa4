"""HER: UVFA whose replay relabels a step, with probability p (0.4), to a structure the
episode achieved later (the "future" strategy). Only unflagged goal structures count as
achieved goals; when the drawn future state is not one, the step keeps its end goal."""

from __future__ import annotations

import numpy as np

from common.episode import Episode
from services.methods.base import Method


class Her(Method):
    """Hindsight experience replay over abstract states."""

    name = "her"

    def label(self, episode: Episode, t: int, rng: np.random.Generator) -> int:
        """With probability ``relabel_prob`` the structure at a uniformly drawn later
        observation t' in t+1..T, if it is an unflagged goal; else the end goal."""
        if rng.random() >= self.relabel_prob:
            return int(episode.end_goal)
        future = int(rng.integers(t + 1, episode.num_steps + 1))
        achieved = int(episode.structures[future])
        if episode.flags[future] or not self.graph.is_goal(achieved):
            return int(episode.end_goal)
        return achieved
