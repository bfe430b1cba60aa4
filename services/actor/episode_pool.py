"""Several environments stepped in turn, with one batched action choice per round."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from common.config import Config
from common.goal_graph import GoalGraph
from services.actor.episode_loop import Env, EpisodeOutcome, PolicyInput, SubgoalEpisode
from services.methods import ActingRule, GoalSampler, SubgoalSource

Choose = Callable[[Sequence[PolicyInput]], Sequence[tuple[int, int]]]
"""Maps the inputs of every active episode to one pixel action each."""

StartEpisode = Callable[[int], SubgoalEpisode | None]
"""Starts the next episode on environment ``i``, or returns None when there is no more work."""


def training_episodes(
    envs: Sequence[Env],
    graph: GoalGraph,
    subgoals: SubgoalSource,
    cfg: Config,
    goals: GoalSampler,
    acting: ActingRule,
) -> StartEpisode:
    """Starts, on environment ``i``, an episode acting by ``acting`` towards an end goal
    drawn from ``goals``, its subgoals from ``subgoals``; never runs dry."""

    def start(i: int) -> SubgoalEpisode:
        return SubgoalEpisode(
            envs[i],
            graph,
            subgoals,
            goals.draw(),
            acting,
            cfg.policy.subgoal_max_steps,
            cfg.run.max_height,
            heightmap_max_m=cfg.model.heightmap_max_m,
        )

    return start


class EpisodePool:
    """Keeps one episode running per environment until the job source runs dry."""

    def __init__(self, num_envs: int, start: StartEpisode) -> None:
        self._start = start
        self._episodes: list[SubgoalEpisode | None] = [start(i) for i in range(num_envs)]

    @property
    def active(self) -> bool:
        """True while some environment still has an episode running."""
        return any(ep is not None for ep in self._episodes)

    def step(self, choose: Choose) -> tuple[int, list[EpisodeOutcome]]:
        """One action in every running episode; returns (env steps taken, finished episodes)."""
        live = [(i, ep) for i, ep in enumerate(self._episodes) if ep is not None]
        if not live:
            return 0, []
        actions = choose([ep.policy_input() for _, ep in live])
        finished: list[EpisodeOutcome] = []
        for (i, ep), (px, py) in zip(live, actions, strict=True):
            outcome = ep.advance(int(px), int(py))
            if outcome is not None:
                finished.append(outcome)
                self._episodes[i] = self._start(i)
        return len(live), finished
