"""Acting with a learned abstraction: a classifier reads the abstract state from the side view.

``LearnedAbstractionEnv`` wraps a ``BlockEnv`` so that ``abstract_state()``, which the
episode loop uses for planning and for its subgoal checks, is a classifier's prediction
from the 72x72 side-view depth image (the paper's real-robot setup), or from it and the
cross view when the classifier reads both. The privileged
abstraction stays available as ``privileged_state()``, and ``progress`` uses it.

``evaluate`` with the ``privileged_score`` hook runs Algorithm 1 on such environments and
scores every trial with the privileged abstraction: success is the reward condition R on the
privileged state of the final scene, whatever the classifier claimed. A trial whose
reading at reset has no plan to its goal (a flagged or unrelated structure) fails at once.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from common.episode import Observation
from common.goal_graph import AbstractState
from services.actor.episode_loop import EpisodeOutcome, reached
from services.actor.evaluate import Score
from services.blocks.env import BlockEnv


class StateClassifier(Protocol):
    """Abstract states from side views: (N, 72, 72) float32 depths in metres, rendered with
    ``supersample`` rays per pixel side, or with ``cross_view`` (N, 2, 72, 72) of the side
    and cross views (``BlockEnv.side_views``) -> N states."""

    supersample: int
    cross_view: bool

    def predict(self, images: np.ndarray) -> list[AbstractState]: ...


@dataclass
class ActingStats:
    """What acting with the classifier looked like on one environment."""

    readings: int = 0  # abstract states read by the classifier
    agreed: int = 0  # ... equal to the privileged abstraction
    episodes: int = 0
    claimed: int = 0  # episodes the loop ended as a success (by the classifier's reading)
    scored: int = 0  # episodes that succeeded by the privileged abstraction
    refused_starts: int = 0  # trials whose reading at reset had no plan


class LearnedAbstractionEnv:
    """A ``BlockEnv`` whose ``abstract_state()`` is ``classifier``'s reading of the side view."""

    def __init__(self, env: BlockEnv, classifier: StateClassifier) -> None:
        self.env, self.classifier = env, classifier
        self.stats = ActingStats()
        self.read_pairs: Counter[tuple[AbstractState, AbstractState]] = Counter()
        """Every reading as (privileged state, classifier's state)."""
        self._obs: Observation | None = None
        self._state: AbstractState | None = None

    def reset(self, goal: int) -> Observation:
        self._obs, self._state = self.env.reset(goal), None
        return self._obs

    def step(self, px: int, py: int) -> Observation:
        self._obs, self._state = self.env.step(px, py), None
        return self._obs

    def abstract_state(self) -> AbstractState:
        """The classifier's reading of the current side view(s) (once per scene)."""
        if self._state is None:
            c = self.classifier
            view = self.env.side_views(c.supersample, c.cross_view)
            self._state = self.classifier.predict(view[None])[0]
            truth = self.env.abstract_state()
            self.stats.readings += 1
            self.stats.agreed += self._state == truth
            self.read_pairs[truth, self._state] += 1
        return self._state

    def privileged_state(self) -> AbstractState:
        """The abstraction of the true poses."""
        return self.env.abstract_state()

    def left_workspace(self) -> bool:
        return self.env.left_workspace()

    def progress(self, goal: int) -> float:
        """Fraction of ``goal``'s blocks correctly placed, by the privileged abstraction."""
        return self.env.progress(goal)

    def scored_success(self, goal: int) -> bool:
        """The reward condition R for ``goal`` on the privileged state of the current scene."""
        if self._obs is None:
            raise RuntimeError("scored_success() before reset()")
        return reached(self.privileged_state(), goal, self._obs, self.env.left_workspace())

    def close(self) -> None:
        self.env.close()


def privileged_score(envs: Sequence[LearnedAbstractionEnv]) -> Score:
    """``evaluate``'s scoring hook for trials on ``envs``: success and progress by the
    privileged abstraction, whatever the classifier claimed; each env's ``stats`` count
    what its classifier did."""

    def score(i: int, goal: int, outcome: EpisodeOutcome | None) -> tuple[bool, float]:
        env = envs[i]
        success = env.scored_success(goal)
        env.stats.episodes += 1
        env.stats.claimed += outcome is not None and outcome.success
        env.stats.scored += success
        env.stats.refused_starts += outcome is None
        return success, env.progress(goal)

    return score
