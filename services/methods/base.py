"""What every training method defines: how its episodes act, which end goals it trains
on, which goal replay trains each sampled step towards, and that step's reward.

A method is one module holding one ``Method`` subclass; ``services.methods`` registers
it by name (the names ``run.method`` accepts are ``common.config.METHOD_DEFAULTS``). The
hooks are used identically by ``gspl train`` and the cluster: the actor loop draws end
goals from ``goal_sampler``, steps episodes under ``acting`` and takes their subgoals from
``subgoal_source`` (the planner, or a learned meta-controller); replay ``check``s every
episode it stores, calls ``label`` and ``reward`` for every sampled transition and adds
the ``meta_batch`` a meta-controller learns from.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, ClassVar, Literal, Protocol, get_args

import numpy as np

from common.batch import MetaBatch
from common.config import Config
from common.episode import Episode
from common.goal_graph import AbstractState, GoalGraph
from common.model import QNetwork
from common.run_graph import run_goal_set
from services.planner.search import Planner

SubgoalTimeout = Literal["fail", "continue", "next"]
SUBGOAL_TIMEOUTS: tuple[str, ...] = get_args(SubgoalTimeout)
"""What a subgoal not reached within ``m`` steps does: ends the episode in failure, is
ignored (the episode goes on to its step limit), or hands over to the next subgoal."""


@dataclass(frozen=True)
class ActingRule:
    """How an episode runs. ``follows_subgoals``: the policy is conditioned on the current
    subgoal, and an unreachable end goal ends the episode (else on the end goal, the
    subgoal only recorded). ``subgoal_timeout``: one of ``SUBGOAL_TIMEOUTS``."""

    follows_subgoals: bool
    subgoal_timeout: SubgoalTimeout

    def __post_init__(self) -> None:
        if self.subgoal_timeout not in SUBGOAL_TIMEOUTS:
            raise ValueError(
                f"subgoal_timeout must be one of {SUBGOAL_TIMEOUTS}, got {self.subgoal_timeout!r}"
            )


SUBGOAL_ACTING = ActingRule(follows_subgoals=True, subgoal_timeout="fail")
"""Algorithm 1 of the paper."""
END_GOAL_ACTING = ActingRule(follows_subgoals=False, subgoal_timeout="continue")
"""A goal-conditioned agent aimed at the end goal for the whole episode (UVFA and kin)."""
META_ACTING = ActingRule(follows_subgoals=True, subgoal_timeout="next")
"""h-DQN: the policy pursues the chosen subgoal for at most ``m`` steps, reached or not,
and then the next subgoal is chosen; the episode runs until the end goal or its limit."""

Explore = Callable[[], float | None]
"""The exploration rate of the next subgoal choice; None chooses greedily."""


class SubgoalSource(Protocol):
    """Gives the subgoal to pursue next (``Planner`` is one; it raises NoPathError when
    the end goal cannot be reached)."""

    def next_subgoal(self, state: AbstractState, end_goal: int) -> int: ...


class GoalSampler(Protocol):
    """Draws the end goal of each training episode and hears how episodes ended; its
    ``state`` (plain JSON values) goes into the trainer's checkpoint."""

    def draw(self) -> int: ...

    def record(self, end_goal: int, success: bool) -> None: ...

    def state(self) -> dict[str, Any]: ...

    def restore(self, state: dict[str, Any]) -> None: ...


class UniformGoals:
    """End goals uniformly from a fixed set (Λ_h)."""

    def __init__(self, goals: Sequence[int], rng: np.random.Generator) -> None:
        if not goals:
            raise ValueError("no training goals to draw from")
        self.goals, self.rng = list(goals), rng

    def draw(self) -> int:
        """One end goal."""
        return int(self.goals[int(self.rng.integers(len(self.goals)))])

    def record(self, end_goal: int, success: bool) -> None:
        """A uniform draw learns nothing from outcomes."""

    def state(self) -> dict[str, Any]:
        """Nothing beyond the goal RNG, which the trainer saves itself."""
        return {}

    def restore(self, state: dict[str, Any]) -> None:
        """Nothing to restore."""


def training_goals(graph: GoalGraph, cfg: Config) -> list[int]:
    """The end goals training episodes are drawn from: the goals of ``run.goal_set`` when
    it is set, else Λ_h's end goals, or every goal of height <= h when ``run.train_goals``
    is ``all_goals``."""
    goals = run_goal_set(graph, cfg)
    if goals is not None:
        return goals
    h = cfg.run.max_height
    return graph.goals(h) if cfg.run.train_goals == "all_goals" else graph.end_goals(h)


def reached_at(episode: Episode, t: int, goal: int) -> bool:
    """The reward condition R for step ``t`` towards ``goal``: the state after the step is
    the goal, unflagged, with an empty hand and nothing out of the workspace."""
    n = t + 1
    return bool(
        episode.structures[n] == goal
        and not episode.flags[n]
        and not episode.holding[n]
        and not episode.left_workspace[n]
    )


class Method:
    """The paper's defaults; a method overrides what it changes."""

    name: ClassVar[str]
    acting: ClassVar[ActingRule] = END_GOAL_ACTING

    def __init__(self, graph: GoalGraph, relabel_prob: float = 0.0) -> None:
        if not 0.0 <= relabel_prob <= 1.0:
            raise ValueError(f"relabel_prob must be in 0..1, got {relabel_prob}")
        self.graph, self.relabel_prob = graph, relabel_prob
        self.planner = Planner(graph)

    @classmethod
    def from_config(cls, graph: GoalGraph, cfg: Config) -> Method:
        """The method as a run's resolved config sets it up."""
        return cls(graph, cfg.replay.relabel_prob)

    def goal_sampler(self, goals: Sequence[int], rng: np.random.Generator) -> GoalSampler:
        """Draws training end goals from ``goals`` (``training_goals``)."""
        return UniformGoals(goals, rng)

    def subgoal_source(
        self, model: QNetwork | None, explore: Explore, rng: np.random.Generator
    ) -> SubgoalSource:
        """Where episodes take their subgoals: the goal graph's planner (``model``: the
        acting network, None where the actor holds none, as with central inference)."""
        return self.planner

    def check(self, episode: Episode) -> None:
        """Raise ValueError naming what the method cannot learn from in ``episode`` (the
        store has checked every index against the graph)."""

    def meta_batch(self, episodes: Sequence[Episode], rng: np.random.Generator) -> MetaBatch | None:
        """The meta-controller's transitions to go with a batch drawn from ``episodes``:
        none without a meta-controller."""
        return None

    def label(self, episode: Episode, t: int, rng: np.random.Generator) -> int:
        """The goal step ``t`` is trained towards: the episode's end goal."""
        return int(episode.end_goal)

    def reward(self, episode: Episode, t: int, goal: int) -> tuple[float, bool]:
        """(reward, terminal) of step ``t`` towards ``goal``: -1 per step, 0 and terminal
        on reaching it."""
        hit = reached_at(episode, t, goal)
        return float(hit) - 1.0, hit
