"""Evaluating a Q-network greedily (epsilon = 0): from a live trainer or a checkpoint file."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.config import Config, config_from_dict
from common.episode import check_heightmap_range
from common.goal_graph import GoalGraph
from common.model import QNetwork
from common.network import build_network
from common.run_dir import RunDir
from common.run_graph import evaluation_goals, run_graph
from services.actor.episode_loop import Env, EpisodeOutcome, PolicyInput
from services.actor.evaluate import GoalResult, Score, evaluate, summary, write_report
from services.actor.policy import Policy
from services.blocks.env import BlockEnv
from services.learner.checkpoint import read_checkpoint
from services.methods import build_method

EVAL_SEED_OFFSET = 500
"""Evaluation simulators are seeded ``run.seed * 1000 + EVAL_SEED_OFFSET + i``."""


def policy_from_checkpoint(path: Path, device: torch.device) -> tuple[QNetwork, Config]:
    """The online network and run config saved in a trainer checkpoint (weights only)."""
    payload = read_checkpoint(path)
    try:
        cfg = config_from_dict(payload["extra"]["config"])
        weights = payload["learner"]["online"]
        state_size = int(payload["extra"]["state_size"])
    except (KeyError, TypeError) as exc:
        raise ValueError(f"{path}: not a gspl trainer checkpoint (missing {exc})") from None
    if not cfg.model.heightmap_max_m > 0:
        raise ValueError(
            f"{path}: the checkpoint records no model.heightmap_max_m (it predates recorded "
            "heightmap ranges); its inputs cannot be reproduced"
        )
    model = build_network(run_graph(cfg), cfg)
    if model.state_size != state_size:
        raise ValueError(
            f"{path}: the checkpoint's states have {state_size} entries; its config's graph "
            f"(run.objects {cfg.run.objects!r}) has {model.state_size}"
        )
    try:
        model.load_state_dict(weights)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"{path}: the checkpoint's network does not fit: {exc}") from None
    return model.to(device).eval(), cfg


def greedy_evaluation(
    model: QNetwork,
    graph: GoalGraph,
    cfg: Config,
    goals: Sequence[int],
    trials: int,
    envs: Sequence[Env],
    device: torch.device,
    on_episode: Callable[[EpisodeOutcome | None], None] | None = None,
    score: Score | None = None,
    rng: np.random.Generator | None = None,
) -> list[GoalResult]:
    """Run the evaluation policy over ``goals``, ``trials`` episodes each: ``eval.policy``
    greedy is the pure argmax; final is the policy training ends with (epsilon 0: Gaussian
    noise of std ``policy.noise_std_end`` on the Q-map, no random pixels; h-DQN's
    meta-controller explores at ``policy.meta_eps_min``). ``score`` judges each
    trial (``evaluate``'s hook: ``privileged_score`` on learned-abstraction envs); the
    policy's noise comes from ``rng`` (default: one seeded by ``run.seed``, the same at
    every call)."""
    policy = Policy.of_network(model, graph, device, cfg.policy)
    rng = rng if rng is not None else np.random.default_rng([cfg.run.seed, 99])
    eps = None if cfg.eval.policy == "greedy" else 0.0

    def choose(inputs: Sequence[PolicyInput]) -> list[tuple[int, int]]:
        return policy.choose(inputs, eps, rng)

    check_heightmap_range(model.heightmap_max_m, max(graph.height(g) for g in goals))
    method = build_method(graph, cfg)
    return evaluate(
        envs,
        graph,
        goals,
        trials,
        choose,
        method.acting,
        cfg.policy.subgoal_max_steps,
        on_episode,
        heightmap_max_m=model.heightmap_max_m,
        subgoals=method.subgoal_source(model, lambda: eps, rng),
        score=score,
    )


class RunEvaluator:
    """The periodic evaluation of a run (both runners): greedy on the end goals of Λ_h
    (or the goals of ``run.goal_set``), ``eval.trials`` each, on simulators of its own
    (made at the first call, released by ``close``); a call writes ``eval/`` (and a copy
    per step under ``eval/steps/``) and returns the ``eval/*`` figures of the metrics
    record."""

    def __init__(self, cfg: Config, graph: GoalGraph, run: RunDir, device: torch.device) -> None:
        self.cfg, self.graph, self.run, self.device = cfg, graph, run, device
        self.goals = evaluation_goals(graph, cfg)
        self.envs: list[BlockEnv] = []

    def __call__(self, model: QNetwork, env_steps: int) -> dict[str, Any]:
        """Evaluate ``model`` at ``env_steps`` and write the reports."""
        cfg = self.cfg
        if not self.envs:
            seed = cfg.run.seed * 1000 + EVAL_SEED_OFFSET
            self.envs.extend(
                BlockEnv(self.graph, seed=seed + i, config=cfg.env) for i in range(cfg.env.num_envs)
            )
        results = greedy_evaluation(
            model, self.graph, cfg, self.goals, cfg.eval.trials, self.envs, self.device
        )
        meta = {
            "run": cfg.run.name,
            "env_steps": env_steps,
            "trials": cfg.eval.trials,
            "policy": cfg.eval.policy,
        }
        write_report(results, meta, self.run.path / "eval")
        write_report(results, meta, self.run.path / "eval" / "steps" / str(env_steps))
        figures = summary(results)
        return {
            "eval/success": round(figures["success"], 4),
            "eval/progress": round(figures["progress"], 4),
            "eval/worst_goal": figures["worst_goal"],
            "eval/per_goal": {r.name: r.success_rate for r in results},
        }

    def close(self) -> None:
        """Release the evaluation simulators."""
        for env in self.envs:
            env.close()
        self.envs.clear()
