"""Collecting (side view, abstract state) pairs from a trained agent's own episodes.

The paper trains its classifier on pairs "collected using the fully trained agent in the
simulator". Here the agent is a Q-network checkpoint acting through the evaluation loop of
`gspl eval` (the planner picks each subgoal, the network places the blocks), so the pairs
are the states that acting with the classifier will meet: wherever the agent's own
placements put the blocks, its failures and flagged states included. Every episode is a
scene; its side view and privileged reading are recorded at reset and after every action.

Episodes run in rounds, one per goal of Λ_H in a seeded random order; the caller supplies
the round (the agent and its policy), this module records and stores what the simulators
show, and stops the round where the last pair is stored. ``collect_from_checkpoint`` makes
the rounds from a checkpoint with `gspl eval`'s greedy evaluation.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import torch

from common.config import checked_eval_policy
from common.episode import Observation, check_heightmap_range
from common.goal_graph import AbstractState, GoalGraph
from common.run_graph import run_graph
from services.abstraction.collect import Frame, read_frame
from services.abstraction.dataset import ChunkWriter
from services.blocks.env import BlockEnv
from services.blocks.heightmap import SIDE_SUPERSAMPLE, checked_supersample
from services.evaluation.greedy import greedy_evaluation, policy_from_checkpoint

MAX_ENVS = 64


@dataclass(frozen=True)
class AgentCollectOptions:
    """Settings of a collection from an agent (recorded in the manifest)."""

    checkpoint: str
    max_height: int = 2
    seed: int = 0
    policy: str = "final"  # gspl eval's policies: greedy (pure argmax) | final (end noise)
    yaw_noise_rad: float = 0.05
    num_envs: int = 4
    side_supersample: int = SIDE_SUPERSAMPLE
    cross_view: bool = False  # also record the side view turned a right angle

    def __post_init__(self) -> None:
        checked_eval_policy(self.policy, "policy")
        if not 1 <= self.max_height <= 5:
            raise ValueError(f"max_height must be in 1..5, got {self.max_height}")
        if self.yaw_noise_rad < 0:
            raise ValueError(f"yaw_noise_rad must be >= 0, got {self.yaw_noise_rad}")
        if not 1 <= self.num_envs <= MAX_ENVS:
            raise ValueError(f"num_envs must be in 1..{MAX_ENVS}, got {self.num_envs}")
        checked_supersample(self.side_supersample)


class _Full(Exception):
    """Raised out of a round once the last pair is stored."""


class PairSink:
    """Stores frames in a ``ChunkWriter`` until ``pairs`` are stored, numbering scenes."""

    def __init__(
        self,
        writer: ChunkWriter,
        pairs: int,
        on_pair: Callable[[Frame, int], None] | None = None,
    ) -> None:
        self.writer, self.pairs, self.on_pair = writer, pairs, on_pair
        self.stored = self.scenes = 0

    @property
    def full(self) -> bool:
        """Whether every pair asked for is stored."""
        return self.stored >= self.pairs

    def new_scene(self) -> int:
        """The id of a scene that starts now."""
        self.scenes += 1
        return self.scenes - 1

    def add(self, frame: Frame, scene: int) -> None:
        """Store one frame of ``scene``."""
        if self.full:
            raise RuntimeError(f"all {self.pairs} pairs are stored")
        self.writer.add(frame.image, frame.state, scene, frame.margin_m, frame.margin_rule)
        self.stored += 1
        if self.on_pair is not None:
            self.on_pair(frame, scene)


class RecordingEnv:
    """A ``BlockEnv`` for the episode loop that sends a frame (with ``cross_view``, of both
    views) to ``sink`` at every reset (a new scene) and after every step; it raises ``_Full``
    out of the loop once the sink holds every pair."""

    def __init__(
        self, env: BlockEnv, sink: PairSink, supersample: int, cross_view: bool = False
    ) -> None:
        self.env, self.sink, self.supersample = env, sink, checked_supersample(supersample)
        self.cross_view = cross_view
        self.scene = -1

    def _record(self) -> None:
        self.sink.add(read_frame(self.env, self.supersample, self.cross_view), self.scene)
        if self.sink.full:
            raise _Full

    def reset(self, goal: int) -> Observation:
        obs = self.env.reset(goal)
        self.scene = self.sink.new_scene()
        self._record()
        return obs

    def step(self, px: int, py: int) -> Observation:
        obs = self.env.step(px, py)
        self._record()
        return obs

    def abstract_state(self) -> AbstractState:
        return self.env.abstract_state()

    def left_workspace(self) -> bool:
        return self.env.left_workspace()

    def progress(self, goal: int) -> float:
        return self.env.progress(goal)

    def close(self) -> None:
        self.env.close()


Round = Callable[[Sequence[RecordingEnv], Sequence[int]], None]
"""Runs one episode per goal on the environments (the agent acting)."""


def collect_from_agent(
    out: Path,
    graph: GoalGraph,
    pairs: int,
    options: AgentCollectOptions,
    make_env: Callable[[int], BlockEnv],
    run_round: Round,
    chunk: int = 5000,
    on_pair: Callable[[Frame, int], None] | None = None,
) -> dict:
    """Collect ``pairs`` pairs into the data folder ``out`` from rounds of the agent's
    episodes over the goals of Λ_H, on ``options.num_envs`` simulators from ``make_env``
    (called with 0, 1, ...); returns the manifest. ``on_pair`` sees every stored frame."""
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1, got {pairs}")
    goals = graph.goals(options.max_height)
    order = np.random.default_rng([options.seed, 3])
    envs: list[RecordingEnv] = []
    try:
        settings = {**asdict(options), "source": "agent", "goals": len(goals)}
        sink = PairSink(ChunkWriter(out, graph, chunk, settings), pairs, on_pair)
        envs.extend(
            RecordingEnv(make_env(i), sink, options.side_supersample, options.cross_view)
            for i in range(options.num_envs)
        )
        while True:
            before = sink.stored
            run_round(envs, [goals[i] for i in order.permutation(len(goals))])
            if sink.stored == before:
                raise RuntimeError("a round of the agent's episodes recorded no frame")
    except _Full:
        pass
    finally:
        for env in envs:
            env.close()
    sink.writer.flush()
    return sink.writer.manifest


def collect_from_checkpoint(
    out: Path, pairs: int, chunk: int, options: AgentCollectOptions, device: torch.device
) -> Callable[[Callable[[Frame, int], None]], dict]:
    """The collection of ``options`` from its checkpoint's episodes, everything checked
    before any work: a function of the progress hook that runs it and returns the manifest.
    ValueError or FileNotFoundError for a checkpoint that cannot act on Λ_H."""
    model, cfg = policy_from_checkpoint(Path(options.checkpoint), device)
    check_heightmap_range(model.heightmap_max_m, options.max_height)
    graph = run_graph(cfg)
    acting_cfg = replace(cfg, eval=replace(cfg.eval, policy=options.policy))
    rng = np.random.default_rng([options.seed, 2])

    def make_env(i: int) -> BlockEnv:
        seed = options.seed * 1000 + i
        return BlockEnv(graph, seed=seed, config=cfg.env, reset_yaw_noise=options.yaw_noise_rad)

    def run_round(recording: Sequence[RecordingEnv], goals: Sequence[int]) -> None:
        greedy_evaluation(model, graph, acting_cfg, goals, 1, recording, device, rng=rng)

    def run(on_pair: Callable[[Frame, int], None]) -> dict:
        return collect_from_agent(out, graph, pairs, options, make_env, run_round, chunk, on_pair)

    return run
