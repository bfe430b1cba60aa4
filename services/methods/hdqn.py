"""h-DQN (after Kulkarni et al. 2016): the planner is replaced by a learned meta-controller.

The meta-controller (``QNetwork.meta``, a two-layer MLP over the encoding of the current
abstract state and the end goal) chooses the next subgoal among ``meta_subgoals``: every
goal structure of height <= h, the abstract states the planner's subgoals come from,
whether or not one is reachable from here. The low-level policy is the paper's Q-network
conditioned on that subgoal and trained towards it exactly as ``ours`` is; a subgoal not
reached within ``m`` steps hands over to the next choice instead of ending the episode.

The meta-controller learns with its own double DQN (in the learner, beside the Q-maps,
discount ``learner.meta_gamma``) on the episode's outcome: a subgoal choice is rewarded 1
when its attempt ends with the end goal built, else 0; it is terminal there or when a
block left the workspace, and bootstraps otherwise (the step limit only truncates). Replay
recovers every choice from the stored episode, since an attempt ends exactly when its
subgoal or the end goal is reached or after ``m`` steps, and draws one choice uniformly
from each sampled episode. Exploration: a uniformly random subgoal with probability
``max(eps, policy.meta_eps_min)``; evaluation chooses greedily.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from common.batch import MetaBatch
from common.config import Config
from common.episode import Episode
from common.goal_graph import AbstractState, GoalGraph
from common.model import QNetwork
from common.run_graph import meta_subgoals
from services.methods.base import META_ACTING, Explore, SubgoalSource, reached_at
from services.methods.ours import Ours


class MetaSubgoals:
    """Subgoals chosen by a network's meta-controller, epsilon-greedily."""

    def __init__(
        self,
        model: QNetwork,
        graph: GoalGraph,
        subgoals: Sequence[int],
        explore: Explore,
        rng: np.random.Generator,
        eps_min: float,
    ) -> None:
        if model.meta_actions != len(subgoals):
            raise ValueError(
                f"the network's meta-controller has {model.meta_actions} outputs, "
                f"not one per subgoal ({len(subgoals)})"
            )
        self.model, self.graph, self.subgoals = model, graph, list(subgoals)
        self.explore, self.rng, self.eps_min = explore, rng, eps_min

    def next_subgoal(self, state: AbstractState, end_goal: int) -> int:
        """A random subgoal with the exploration rate, else the meta-controller's best."""
        eps = self.explore()
        if eps is not None and self.rng.random() < max(eps, self.eps_min):
            return self.subgoals[int(self.rng.integers(len(self.subgoals)))]
        return self.subgoals[int(np.argmax(self.values(state, end_goal)))]

    @torch.no_grad()
    def values(self, state: AbstractState, end_goal: int) -> np.ndarray:
        """The meta-controller's Q-value of every subgoal, in ``subgoals`` order."""
        device = next(self.model.parameters()).device
        pair = torch.from_numpy(self.graph.encode_pair(state, end_goal)).to(device)
        return self.model.meta_q(pair[None])[0].float().cpu().numpy()


class Hdqn(Ours):
    """A meta-controller chooses the subgoals; the Q-network learns them as in ``ours``."""

    name = "hdqn"
    acting = META_ACTING

    def __init__(
        self,
        graph: GoalGraph,
        relabel_prob: float = 0.0,
        *,
        subgoals: Sequence[int] | None = None,
        subgoal_max_steps: int = 4,
        eps_min: float = 0.1,
    ) -> None:
        super().__init__(graph, relabel_prob)
        if subgoal_max_steps < 1:
            raise ValueError(f"subgoal_max_steps must be >= 1, got {subgoal_max_steps}")
        self.subgoals = list(graph.goals() if subgoals is None else subgoals)  # default: all
        if not self.subgoals:
            raise ValueError("a meta-controller needs at least one subgoal to choose")
        self.action_of = {g: i for i, g in enumerate(self.subgoals)}
        self.m, self.eps_min = subgoal_max_steps, eps_min

    @classmethod
    def from_config(cls, graph: GoalGraph, cfg: Config) -> Hdqn:
        """Subgoals ``meta_subgoals``, attempts of ``policy.subgoal_max_steps``."""
        return cls(
            graph,
            cfg.replay.relabel_prob,
            subgoals=meta_subgoals(graph, cfg),
            subgoal_max_steps=cfg.policy.subgoal_max_steps,
            eps_min=cfg.policy.meta_eps_min,
        )

    def subgoal_source(
        self, model: QNetwork | None, explore: Explore, rng: np.random.Generator
    ) -> SubgoalSource:
        """The network's meta-controller; raises ValueError without a network."""
        if model is None:
            raise ValueError("h-DQN chooses subgoals with the network: the actor needs its own")
        return MetaSubgoals(model, self.graph, self.subgoals, explore, rng, self.eps_min)

    def attempts(self, episode: Episode) -> list[tuple[int, int]]:
        """(first step, last step) of every subgoal attempt, in order; raises ValueError
        when the recorded subgoal changes inside one (no h-DQN episode does that)."""
        bounds: list[tuple[int, int]] = []
        start, last = 0, episode.num_steps - 1
        for t in range(episode.num_steps):
            subgoal = int(episode.subgoals[start])
            if int(episode.subgoals[t]) != subgoal:
                raise ValueError(
                    f"episode changes subgoal at step {t} inside an attempt begun at step "
                    f"{start}: not an h-DQN episode with m = {self.m}"
                )
            ends = (
                t == last
                or t - start + 1 >= self.m
                or reached_at(episode, t, subgoal)
                or reached_at(episode, t, int(episode.end_goal))
            )
            if ends:
                bounds.append((start, t))
                start = t + 1
        return bounds

    def check(self, episode: Episode) -> None:
        """Every subgoal is one the meta-controller can choose, and the attempts parse."""
        unknown = sorted({int(g) for g in episode.subgoals} - set(self.action_of))
        if unknown:
            raise ValueError(
                f"episode subgoal {self.graph.name(unknown[0])!r} is not among the "
                f"meta-controller's {len(self.subgoals)} subgoals"
            )
        self.attempts(episode)

    def meta_batch(self, episodes: Sequence[Episode], rng: np.random.Generator) -> MetaBatch:
        """One subgoal choice drawn uniformly from each episode's attempts."""
        rows = []
        for episode in episodes:
            bounds = self.attempts(episode)
            start, end = bounds[int(rng.integers(len(bounds)))]
            rows.append(self._transition(episode, start, end))
        state, action, reward, done, nxt = zip(*rows, strict=True)
        return MetaBatch(
            state_goal=np.stack(state),
            action=np.array(action, dtype=np.int64),
            reward=np.array(reward, dtype=np.float32),
            done=np.array(done, dtype=np.bool_),
            next_state_goal=np.stack(nxt),
        )

    def _transition(
        self, episode: Episode, start: int, end: int
    ) -> tuple[np.ndarray, int, float, bool, np.ndarray]:
        goal = int(episode.end_goal)

        def pair(n: int) -> np.ndarray:
            state = AbstractState(int(episode.structures[n]), bool(episode.flags[n]))
            return self.graph.encode_pair(state, goal)

        built = reached_at(episode, end, goal)
        done = built or bool(episode.left_workspace[end + 1])
        action = self.action_of[int(episode.subgoals[start])]
        return pair(start), action, float(built), done, pair(end + 1)
