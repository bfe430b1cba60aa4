"""Drivers behind `gspl train` and `gspl eval`: progress bars, summaries and reports."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any, NamedTuple

import torch
from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from common.config import Config
from common.goal_graph import GoalGraph
from common.goal_sets import parse_goal_set
from common.model import QNetwork, torch_device
from common.run_graph import run_graph
from services.actor.env import BlockEnv
from services.actor.evaluate import markdown_table, results_json, write_report
from services.local.evaluation import greedy_evaluation, policy_from_checkpoint
from services.local.trainer import LocalTrainer

STDERR = Console(stderr=True)


def _bar(description: str, quiet: bool = False) -> Progress:
    return Progress(
        TextColumn(f"[bold]{description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        TextColumn("{task.fields[info]}"),
        console=STDERR,
        disable=quiet,
    )


def _fmt(value: Any, pattern: str) -> str:
    return "-" if value is None else pattern.format(value)


def run_training(trainer: LocalTrainer) -> dict:
    """Train with a live progress bar (the run ends with its greedy evaluation); returns the
    run's summary (also in ``finished.json``). Closes the trainer."""
    cfg, run_dir = trainer.cfg, trainer.run
    try:
        with _bar(f"train {cfg.run.name}") as bar:
            task = bar.add_task(
                "train", total=cfg.run.env_steps, completed=trainer.status().env_steps, info=""
            )

            def on_log(r: dict[str, Any]) -> None:
                if r.get("final"):
                    bar.update(task, completed=r["env_steps"], info="evaluated")
                    return
                info = (
                    f"success {_fmt(r['charts/success_rate'], '{:.0%}')}"
                    f"  loss {_fmt(r['losses/td_loss'], '{:.4f}')}"
                    f"  eps {r['charts/epsilon']:.2f}  {r['charts/SPS']:.1f} steps/s"
                    f"  updates {r['updates']}"
                )
                bar.update(task, completed=r["env_steps"], info=info)

            summary = trainer.train(on_log)
        report = run_dir.path / "eval" / "eval.md"
        if report.exists():
            print(report.read_text())
        return summary
    finally:
        trainer.close()


class EvaluationSetup(NamedTuple):
    """What ``gspl eval`` evaluates: a checkpoint's network and config (its
    ``eval.policy`` overridden when asked), the run's graph and the goals, on a device."""

    model: QNetwork
    cfg: Config
    graph: GoalGraph
    goals: list[int]
    device: torch.device


def evaluation_setup(
    checkpoint: Path,
    max_height: int | None,
    goal_set: str | None,
    device_name: str,
    policy: str | None,
) -> EvaluationSetup:
    """Load ``checkpoint`` and pick the goals: Λ_h's end goals, else ``goal_set``; raises
    ValueError naming a bad policy, checkpoint or goal set."""
    device = torch_device(device_name)
    model, cfg = policy_from_checkpoint(checkpoint, device)
    graph = run_graph(cfg)
    if policy is not None:
        if policy not in ("greedy", "final"):
            raise ValueError(f"--policy must be greedy or final, got {policy!r}")
        cfg = replace(cfg, eval=replace(cfg.eval, policy=policy))
    if max_height is not None:
        goals = graph.end_goals(max_height)
    else:
        goals = parse_goal_set(graph, goal_set or "")
    return EvaluationSetup(model, cfg, graph, goals, device)


def run_evaluation(
    checkpoint: Path,
    max_height: int | None,
    goal_set: str | None,
    trials: int,
    num_envs: int,
    seed: int,
    device_name: str,
    out: Path | None,
    quiet: bool,
    policy: str | None = None,
) -> tuple[dict[str, Any], str]:
    """Evaluate a checkpoint with ``policy`` (default: its run's ``eval.policy``); saves
    eval.json and eval.md and returns (JSON doc, markdown)."""
    model, cfg, graph, goals, device = evaluation_setup(
        checkpoint, max_height, goal_set, device_name, policy
    )
    envs = [BlockEnv(graph, seed=seed + i, config=cfg.env) for i in range(num_envs)]
    try:
        with _bar("eval", quiet) as bar:
            task = bar.add_task("eval", total=len(goals) * trials, info="")
            results = greedy_evaluation(
                model, graph, cfg, goals, trials, envs, device, lambda _: bar.advance(task)
            )
    finally:
        for env in envs:
            env.close()
    meta = {
        "checkpoint": str(checkpoint),
        "trials": trials,
        "seed": seed,
        "policy": cfg.eval.policy,
    }
    write_report(results, meta, out or checkpoint.parent.parent / "eval")
    return results_json(results, meta), markdown_table(results)
