"""A run's goal graph and goal set, from its config: ``run.objects`` and ``run.goal_set``.

Both runners, the evaluation and the services take the graph from here, so every part of
a run (actors, replay, learner, evaluation) encodes states over the same structures.
"""

from __future__ import annotations

from common.config import META_CONTROLLER_METHODS, Config
from common.goal_graph import GoalGraph, novel_graph
from common.goal_sets import parse_goal_set


def run_graph(cfg: Config) -> GoalGraph:
    """The paper's graph extended with the novel ``run.objects`` (itself when there are
    none); built once per set of objects."""
    return novel_graph(cfg.run.objects)


def run_goal_set(graph: GoalGraph, cfg: Config) -> list[int] | None:
    """The goals ``run.goal_set`` names (the run trains and is evaluated on them), or
    None when it is empty (Λ_h)."""
    return parse_goal_set(graph, cfg.run.goal_set) if cfg.run.goal_set else None


def evaluation_goals(graph: GoalGraph, cfg: Config) -> list[int]:
    """The goals a run is evaluated on: ``run.goal_set``, else the end goals of Λ_h."""
    goals = run_goal_set(graph, cfg)
    return graph.end_goals(cfg.run.max_height) if goals is None else goals


def meta_subgoals(graph: GoalGraph, cfg: Config) -> list[int]:
    """The subgoals a meta-controller method (h-DQN) chooses among, in the order of the
    meta-controller's outputs: every goal structure of height <= ``run.max_height``, the
    same abstract states the planner's subgoals come from. Empty for the other methods."""
    if cfg.run.method not in META_CONTROLLER_METHODS:
        return []
    return graph.goals(cfg.run.max_height)
