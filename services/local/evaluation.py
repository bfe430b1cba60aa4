"""Evaluating a Q-network greedily (epsilon = 0): from a live trainer or a checkpoint file."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch

from common.config import Config, config_from_dict
from common.goal_graph import GoalGraph
from common.model import QNetwork
from services.actor.env import BlockEnv
from services.actor.episode_loop import EpisodeOutcome, PolicyInput
from services.actor.evaluate import GoalResult, evaluate
from services.actor.policy import Policy


def policy_from_checkpoint(path: Path, device: torch.device) -> tuple[QNetwork, Config]:
    """The online network and run config saved in a trainer checkpoint (weights only)."""
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path}")
    payload = torch.load(path, map_location="cpu", weights_only=True)
    try:
        cfg = config_from_dict(payload["extra"]["config"])
        weights = payload["learner"]["online"]
        state_size = int(payload["extra"]["state_size"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a gspl trainer checkpoint (missing {exc})") from None
    model = QNetwork(state_size, cfg.model.width)
    model.load_state_dict(weights)
    return model.to(device).eval(), cfg


def greedy_evaluation(
    model: QNetwork,
    graph: GoalGraph,
    cfg: Config,
    goals: Sequence[int],
    trials: int,
    envs: Sequence[BlockEnv],
    device: torch.device,
    on_episode: Callable[[EpisodeOutcome], None] | None = None,
) -> list[GoalResult]:
    """Run the greedy policy (no exploration noise) over ``goals``, ``trials`` episodes each."""
    policy = Policy(model, graph, device, cfg.policy)
    rng = np.random.default_rng([cfg.run.seed, 99])

    def choose(inputs: Sequence[PolicyInput]) -> list[tuple[int, int]]:
        return policy.choose(inputs, None, rng)

    return evaluate(
        envs, graph, goals, trials, choose, cfg.run.method, cfg.policy.subgoal_max_steps, on_episode
    )
