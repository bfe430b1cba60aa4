"""What `gspl eval` evaluates: the request (checkpoint, goals, trials, simulators, policy)
and what it loads from it (network, config, graph, goals, device)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, NamedTuple

import torch

from common.config import Config, checked_eval_policy
from common.goal_graph import GoalGraph
from common.goal_sets import parse_goal_set
from common.model import QNetwork, torch_device
from common.run_graph import run_graph
from services.evaluation.greedy import policy_from_checkpoint


@dataclass(frozen=True, kw_only=True)
class EvalRequest:
    """What `gspl eval` was asked: a checkpoint, the goals (Λ_h's end goals or a goal set),
    trials per goal, simulators and their first seed, device, report folder, whether to
    show progress, and the policy (None: the run's ``eval.policy``)."""

    checkpoint: Path
    max_height: int | None
    goal_set: str | None
    trials: int
    num_envs: int
    seed: int
    device_name: str
    out: Path | None
    quiet: bool
    policy: str | None = None

    def meta(self, cfg: Config) -> dict[str, Any]:
        """The report's header fields for the evaluation with ``cfg``."""
        return {
            "checkpoint": str(self.checkpoint),
            "trials": self.trials,
            "seed": self.seed,
            "policy": cfg.eval.policy,
        }


class EvaluationSetup(NamedTuple):
    """What ``gspl eval`` evaluates: a checkpoint's network and config (its
    ``eval.policy`` overridden when asked), the run's graph and the goals, on a device."""

    model: QNetwork
    cfg: Config
    graph: GoalGraph
    goals: list[int]
    device: torch.device


def evaluation_setup(request: EvalRequest) -> EvaluationSetup:
    """Load the request's checkpoint and pick the goals: Λ_h's end goals, else the goal
    set; raises ValueError naming a bad policy, checkpoint or goal set."""
    device = torch_device(request.device_name)
    model, cfg = policy_from_checkpoint(request.checkpoint, device)
    graph = run_graph(cfg)
    policy = request.policy
    if policy is not None:
        cfg = replace(cfg, eval=replace(cfg.eval, policy=checked_eval_policy(policy, "--policy")))
    if request.max_height is not None:
        goals = graph.end_goals(request.max_height)
    else:
        goals = parse_goal_set(graph, request.goal_set or "")
    return EvaluationSetup(model, cfg, graph, goals, device)
