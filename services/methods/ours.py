"""The paper's method: the policy pursues the planner's next subgoal for at most m steps,
and replay trains every step towards the subgoal it pursued."""

from __future__ import annotations

import numpy as np

from common.episode import Episode
from services.methods.base import SUBGOAL_ACTING, Method


class Ours(Method):
    """Graph-structured policy learning (Algorithm 1)."""

    name = "ours"
    acting = SUBGOAL_ACTING

    def label(self, episode: Episode, t: int, rng: np.random.Generator) -> int:
        """The subgoal the planner gave at step ``t``."""
        return int(episode.subgoals[t])
