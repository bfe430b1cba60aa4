"""The Q-network of a run, built the same way by every part of it (actors, learner,
trainer, evaluation, checkpoints), so published weights always fit."""

from __future__ import annotations

from common.config import Config
from common.goal_graph import GoalGraph
from common.model import QNetwork
from common.run_graph import meta_subgoals


def build_network(graph: GoalGraph, cfg: Config) -> QNetwork:
    """The run's network over ``graph``: its resolved ``model`` section, with a
    meta-controller over ``meta_subgoals`` for the methods that learn their subgoals."""
    return QNetwork.from_config(graph.state_size, cfg.model, len(meta_subgoals(graph, cfg)))
