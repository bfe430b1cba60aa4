"""Algorithm 1 of the paper for one environment, stepped one action at a time.

An episode draws an end goal, asks the planner for the next subgoal, and runs the
subgoal policy for at most ``m`` steps; it ends in failure as soon as a subgoal is
not reached in time (or a block leaves the workspace) and in success when the end
goal is reached. The loop is a small state machine (``policy_input`` then
``advance``) so that a trainer can batch the action choice of several environments.

The method's ``ActingRule`` says what the policy is conditioned on: the current subgoal
(``ours``: a subgoal not reached in ``m`` steps fails the episode; h-DQN: it hands over to
the next subgoal) or the end goal (UVFA and its kin: no subgoal termination; the episode
runs until the end goal or the step limit). Either way every step records the subgoal
proposed, so replay can label a step by subgoal or by end goal. Subgoals come from a
``SubgoalSource``: the planner, or h-DQN's meta-controller.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from common.episode import (
    IN_HAND_MAX_M,
    Episode,
    Observation,
    max_episode_steps,
    quantize,
)
from common.goal_graph import AbstractState, GoalGraph
from services.methods import ActingRule, SubgoalSource
from services.planner.search import NoPathError


class Env(Protocol):
    """The part of ``services.blocks.env.BlockEnv`` the loop uses."""

    def reset(self, goal: int) -> Observation: ...

    def step(self, px: int, py: int) -> Observation: ...

    def abstract_state(self) -> AbstractState: ...

    def left_workspace(self) -> bool: ...

    def progress(self, goal: int) -> float: ...


@dataclass(frozen=True)
class PolicyInput:
    """What the policy needs for one action: observation, current state, conditioning goal."""

    observation: Observation
    state: AbstractState
    goal: int


@dataclass
class EpisodeOutcome:
    """A finished episode: the record for replay and the figures for metrics."""

    episode: Episode
    success: bool
    progress: float
    subgoal_results: list[tuple[int, bool]] = field(default_factory=list)

    @property
    def steps(self) -> int:
        """Actions taken."""
        return self.episode.num_steps


class _Recorder:
    """Collects quantized observations and actions of one episode."""

    def __init__(self, heightmap_max_m: float) -> None:
        self.heightmap_max_m = heightmap_max_m
        self.heightmaps: list[np.ndarray] = []
        self.in_hands: list[np.ndarray] = []
        self.holding: list[bool] = []
        self.structures: list[int] = []
        self.flags: list[bool] = []
        self.left: list[bool] = []
        self.actions: list[tuple[int, int]] = []
        self.subgoals: list[int] = []

    def observe(self, obs: Observation, state: AbstractState, left: bool) -> None:
        self.heightmaps.append(quantize(obs.heightmap, self.heightmap_max_m))
        self.in_hands.append(quantize(obs.in_hand, IN_HAND_MAX_M))
        self.holding.append(bool(obs.holding))
        self.structures.append(state.structure)
        self.flags.append(state.flag)
        self.left.append(left)

    def act(self, px: int, py: int, subgoal: int) -> None:
        self.actions.append((px, py))
        self.subgoals.append(subgoal)

    def episode(self, end_goal: int) -> Episode:
        episode = Episode(
            end_goal=end_goal,
            heightmaps=np.stack(self.heightmaps),
            in_hands=np.stack(self.in_hands),
            holding=np.array(self.holding, dtype=np.bool_),
            structures=np.array(self.structures, dtype=np.int16),
            flags=np.array(self.flags, dtype=np.bool_),
            left_workspace=np.array(self.left, dtype=np.bool_),
            actions=np.array(self.actions, dtype=np.int16).reshape(-1, 2),
            subgoals=np.array(self.subgoals, dtype=np.int16),
        )
        episode.validate()
        return episode


def reached(state: AbstractState, goal: int, obs: Observation, left: bool) -> bool:
    """The reward condition R: at the goal, unflagged, hand empty, nothing out of bounds."""
    return state.structure == goal and not state.flag and not obs.holding and not left


class SubgoalEpisode:
    """One episode of Algorithm 1 on one environment; its record stores heightmaps over
    0..``heightmap_max_m`` metres."""

    def __init__(
        self,
        env: Env,
        graph: GoalGraph,
        subgoals: SubgoalSource,
        end_goal: int,
        acting: ActingRule,
        subgoal_max_steps: int = 4,
        max_height: int = 5,
        *,
        heightmap_max_m: float,
    ) -> None:
        self.env, self.graph, self.subgoals = env, graph, subgoals
        self.end_goal, self.acting = end_goal, acting
        self.subgoal_max_steps = subgoal_max_steps
        self.max_steps = max_episode_steps(subgoal_max_steps, max_height)
        self._record = _Recorder(heightmap_max_m)
        self._obs = env.reset(end_goal)
        self._state = env.abstract_state()
        self._record.observe(self._obs, self._state, env.left_workspace())
        self._subgoal = subgoals.next_subgoal(self._state, end_goal)
        self._subgoal_steps = 0
        self._results: list[tuple[int, bool]] = []

    @property
    def subgoal(self) -> int:
        """The subgoal being pursued now."""
        return self._subgoal

    def policy_input(self) -> PolicyInput:
        """Inputs for the next action."""
        goal = self._subgoal if self.acting.follows_subgoals else self.end_goal
        return PolicyInput(self._obs, self._state, goal)

    def advance(self, px: int, py: int) -> EpisodeOutcome | None:
        """Take one action; return the outcome when the episode has ended."""
        self._record.act(px, py, self._subgoal)
        self._obs = self.env.step(px, py)
        self._state = self.env.abstract_state()
        left = self.env.left_workspace()
        self._record.observe(self._obs, self._state, left)
        self._subgoal_steps += 1
        steps = len(self._record.actions)
        if reached(self._state, self.end_goal, self._obs, left):
            self._results.append((self._subgoal, True))
            return self._finish(True)
        subgoal_reached = reached(self._state, self._subgoal, self._obs, left)
        if left or steps >= self.max_steps:
            self._results.append((self._subgoal, subgoal_reached))
            return self._finish(False)
        if subgoal_reached:
            self._results.append((self._subgoal, True))
            return self._next_subgoal()
        timeout = self.acting.subgoal_timeout
        if self._subgoal_steps >= self.subgoal_max_steps and timeout != "continue":
            self._results.append((self._subgoal, False))
            if timeout == "fail":
                return self._finish(False)
            return self._next_subgoal()
        if not self.acting.follows_subgoals and not self._obs.holding:
            return self._replan()
        return None

    def _next_subgoal(self) -> EpisodeOutcome | None:
        self._subgoal_steps = 0
        return self._replan()

    def _replan(self) -> EpisodeOutcome | None:
        try:
            self._subgoal = self.subgoals.next_subgoal(self._state, self.end_goal)
        except NoPathError:
            if self.acting.follows_subgoals:
                return self._finish(False)
            self._subgoal = self.end_goal
        return None

    def _finish(self, success: bool) -> EpisodeOutcome:
        return EpisodeOutcome(
            episode=self._record.episode(self.end_goal),
            success=success,
            progress=self.env.progress(self.end_goal),
            subgoal_results=self._results,
        )
