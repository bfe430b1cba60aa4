"""The actor's work without transport: Algorithm 1 over several simulators with one policy.

``ActorLoop`` owns ``cfg.env.num_envs`` BlockEnvs, an EpisodePool of SubgoalEpisodes and
an epsilon-greedy Policy: on its own QNetwork, or, given other ``Actions`` (the inference
role's, with ``cluster.inference = "central"``), on none. Each ``step()`` takes one batched
action in every environment and returns the episodes that finished, already wrapped as
EpisodeMessages, each with the weights version its last action was chosen with. The
distributed actor (``services.actor.service``) feeds it weights (or its inference client)
and ships its episodes; ``gspl bench cluster`` runs it bare as the no-transport baseline.

Seeding rule: the actor's root is ``numpy.random.SeedSequence([run.seed, actor_id])``.
Its first 32-bit word is the actor seed carried in every EpisodeMessage; its three
spawned children seed, in order, the simulators (one 32-bit word per env), the end-goal
draws and the policy's exploration. The same run seed and id replay the same goals and
layouts; different ids never share a stream.

Epsilon rule: the schedule runs over the run's env steps. Replay counts every step it
stores and tells the actor that figure in each insert reply (``observe_run_steps``); the
actor adds the steps it has taken since. So a restarted or late actor resumes at the
run's epsilon, and the figure stays true whatever the update ratio or the actor count.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from common.config import Config
from common.goal_graph import GoalGraph
from common.network import build_network
from common.run_graph import run_graph
from common.schedule import epsilon_schedule
from common.wire import EpisodeMessage, WeightsMessage
from services.actor.episode_loop import EpisodeOutcome, PolicyInput
from services.actor.episode_pool import EpisodePool, training_episodes
from services.actor.policy import Actions, NetworkActions, Policy, novelty_exploration
from services.blocks.env import BlockEnv
from services.methods import build_method, training_goals


@dataclass(frozen=True)
class ActorSeeds:
    """Every seed of one actor, derived from the run seed and the actor id."""

    seed: int
    env_seeds: tuple[int, ...]
    goals: np.random.SeedSequence
    policy: np.random.SeedSequence


def actor_seeds(run_seed: int, actor_id: int, num_envs: int) -> ActorSeeds:
    """The seeds of actor ``actor_id`` (see the module docstring for the rule)."""
    if run_seed < 0 or actor_id < 0:
        raise ValueError(f"run seed and actor id must be >= 0, got {run_seed} and {actor_id}")
    root = np.random.SeedSequence([run_seed, actor_id])
    envs, goals, policy = root.spawn(3)
    env_seeds = tuple(int(s) for s in envs.generate_state(num_envs, np.uint32))
    return ActorSeeds(int(root.generate_state(1, np.uint32)[0]), env_seeds, goals, policy)


@dataclass(frozen=True)
class Finished:
    """A finished episode: the message for replay and the outcome for metrics."""

    message: EpisodeMessage
    outcome: EpisodeOutcome


class ActorLoop:
    """Algorithm 1 on ``cfg.env.num_envs`` simulators, acting with weights it is given, or
    through ``actions`` (then it holds no network)."""

    def __init__(
        self,
        cfg: Config,
        actor_id: int,
        graph: GoalGraph | None = None,
        actions: Actions | None = None,
    ) -> None:
        self.cfg, self.actor_id = cfg, actor_id
        self.graph = graph or run_graph(cfg)
        self.seeds = actor_seeds(cfg.run.seed, actor_id, cfg.env.num_envs)
        self.network: NetworkActions | None = None
        if actions is None:
            own = build_network(self.graph, cfg).requires_grad_(False)
            self.network = actions = NetworkActions(own, self.graph, torch.device("cpu"))
        self.actions = actions
        self.policy = Policy(self.actions, cfg.policy)
        self.schedule = epsilon_schedule(cfg)
        self.goal_rng = np.random.default_rng(self.seeds.goals)
        self.method = build_method(self.graph, cfg)
        self.goals = self.method.goal_sampler(training_goals(self.graph, cfg), self.goal_rng)
        self.policy_rng = np.random.default_rng(self.seeds.policy)
        model = None if self.network is None else self.network.model
        self.subgoals = self.method.subgoal_source(model, self.epsilon, self.policy_rng)
        self.env_steps = 0
        self._report = (0, 0)  # (the run's env steps at replay's last report, ours then)
        self.episodes = 0
        self.envs = [BlockEnv(self.graph, seed=s, config=cfg.env) for s in self.seeds.env_seeds]
        self._pool: EpisodePool | None = None

    @property
    def version(self) -> int:
        """The weights version of the last action (-1 before any weights)."""
        return self.actions.version

    def load(self, weights: WeightsMessage) -> None:
        """Act with ``weights`` from now on (raises ValueError for tensors that do not fit,
        or when the actions come from elsewhere)."""
        if self.network is None:
            raise ValueError("this actor's actions come from the inference role: no weights")
        self.network.load(weights)

    def observe_run_steps(self, run_env_steps: int) -> None:
        """Replay's count of the run's env steps, from an insert reply (any thread)."""
        self._report = (run_env_steps, self.env_steps)

    def run_steps(self) -> int:
        """The run's env steps: replay's last count plus this actor's steps since."""
        run_steps, own = self._report
        return run_steps + self.env_steps - own

    def epsilon(self) -> float:
        """The exploration rate the next action uses."""
        return self.schedule(self.run_steps())

    def step(self) -> tuple[int, list[Finished]]:
        """One action in every environment: (env steps taken, episodes that finished)."""
        if self._pool is None:
            start = training_episodes(
                self.envs, self.graph, self.subgoals, self.cfg, self.goals, self.method.acting
            )
            self._pool = EpisodePool(len(self.envs), start)
        steps, outcomes = self._pool.step(self._choose)
        self.env_steps += steps
        finished = []
        for outcome in outcomes:
            self.goals.record(outcome.episode.end_goal, outcome.success)
            message = EpisodeMessage(
                outcome.episode,
                actor_id=self.actor_id,
                policy_version=max(self.version, 0),
                seed=self.seeds.seed,
                actor_env_steps=self.env_steps,
                episode_index=self.episodes,
                progress=outcome.progress,
                heightmap_max_m=self.cfg.model.heightmap_max_m,
            )
            self.episodes += 1
            finished.append(Finished(message, outcome))
        return steps, finished

    def _choose(self, inputs: list[PolicyInput]) -> list[tuple[int, int]]:
        eps: float | list[float | None] = self.epsilon()
        if self.cfg.policy.novelty_eps:
            eps = novelty_exploration(self.graph, inputs, eps)
        return self.policy.choose(inputs, eps, self.policy_rng)

    def close(self) -> None:
        """Release the simulators."""
        for env in self.envs:
            env.close()
