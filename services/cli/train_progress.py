"""Drivers behind `gspl train` and `gspl eval`: progress bars, summaries and reports."""

from __future__ import annotations

import time
from typing import Any

from common.progress_bar import STDERR, progress_bar
from common.wire import RunStatus
from services.actor.evaluate import markdown_table, results_json, write_report
from services.blocks.env import BlockEnv
from services.evaluation.greedy import greedy_evaluation
from services.evaluation.request import EvalRequest, evaluation_setup
from services.local.trainer import LocalTrainer


def _fmt(value: Any, pattern: str) -> str:
    return "-" if value is None else pattern.format(value)


PLAIN_EVERY_S = 30.0
"""Period of the plain progress line when stderr is not a terminal."""


def run_training(trainer: LocalTrainer) -> dict:
    """Train with a live progress bar, or a plain line every ``PLAIN_EVERY_S`` when stderr
    is not a terminal (the run ends with its greedy evaluation); returns the run's summary
    (also in ``finished.json``). Closes the trainer."""
    STDERR.print(
        f"gspl train {trainer.cfg.run.name}: precision {trainer.agent.precision.describe()}, "
        f"{trainer.threads} torch thread(s)",
        highlight=False,
    )
    try:
        summary = _train_withprogress_bar(trainer) if STDERR.is_terminal else _train_plain(trainer)
        report = trainer.run.path / "eval" / "eval.md"
        if report.exists():
            print(report.read_text())
        return summary
    finally:
        trainer.close()


def _train_withprogress_bar(trainer: LocalTrainer) -> dict:
    cfg = trainer.cfg
    with progress_bar(f"train {cfg.run.name}") as bar:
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

        return trainer.train(on_log)


def _train_plain(trainer: LocalTrainer) -> dict:
    """Training for a log file: one plain line every ``PLAIN_EVERY_S``."""
    cfg, started = trainer.cfg, time.monotonic()

    def on_beat(status: RunStatus, updates: int) -> None:
        STDERR.print(
            f"gspl train {cfg.run.name}: [{time.monotonic() - started:6.0f}s] env "
            f"{status.env_steps}/{cfg.run.env_steps} steps, {status.episodes} episodes, "
            f"{updates} updates, recent success {_fmt(_rate(status.recent_success), '{:.0%}')}",
            highlight=False,
        )

    return trainer.train(on_beat=on_beat, beat_every_s=PLAIN_EVERY_S)


def _rate(value: float) -> float | None:
    return None if value < 0 else value


def run_evaluation(request: EvalRequest) -> tuple[dict[str, Any], str]:
    """Evaluate a checkpoint as ``request`` asks; saves eval.json and eval.md and returns
    (JSON doc, markdown)."""
    model, cfg, graph, goals, device = evaluation_setup(request)
    seed, trials = request.seed, request.trials
    envs = [BlockEnv(graph, seed=seed + i, config=cfg.env) for i in range(request.num_envs)]
    try:
        with progress_bar("eval", request.quiet) as bar:
            task = bar.add_task("eval", total=len(goals) * trials, info="")
            results = greedy_evaluation(
                model, graph, cfg, goals, trials, envs, device, lambda _: bar.advance(task)
            )
    finally:
        for env in envs:
            env.close()
    meta = request.meta(cfg)
    write_report(results, meta, request.out or request.checkpoint.parent.parent / "eval")
    return results_json(results, meta), markdown_table(results)
