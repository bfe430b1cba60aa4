"""The run record both runners keep in ``runs/<name>/``: metrics lines, periodic greedy
evaluations, and the summary written when the run finishes.

``RunRecorder.tick`` is called by the learner's loop with replay's RunStatus; it appends
a metrics record every ``LOG_EVERY_STEPS`` of the run's env steps (CleanRL-style names,
see ``common.metrics.JSONL_TO_PROMETHEUS``) and starts a greedy evaluation each time the
run passes a multiple of ``eval.every_env_steps``. Evaluation runs on a snapshot of the
online weights, in a thread (``background=True``, the cluster: updates go on meanwhile,
sharing the cores, so acting slows a little while it runs) or inline (the single-process
trainer, which steps everything in turn). An evaluation due while the previous one still
runs is skipped and logged as an ``eval_skipped`` event. The evaluation
itself is injected (``Evaluate``) by the runner, since it needs the simulator, a layer
above the learner.

With ``run.stop_at_success`` > 0, the first periodic evaluation whose success rate is at
or above it sets ``target_reached`` (its env steps); the runner then ends the run as at
the budget, and ``finish`` records why the run stopped: ``stop_reason`` ``target`` or
``budget`` (the final evaluation never changes it). A run resumed after stopping at a
target it still has ends again at once, as a run resumed after its budget does.

Every evaluation (periodic or final) is offered to the run's ``best.pt``
(``services.learner.best``), which keeps the evaluated snapshot when its ``eval/success``
beats the best so far.

With ``run.tensorboard`` the metrics records and evaluations are also written as
TensorBoard scalars in the run folder (``services.learner.tensorboard``), each number
under its ``metrics.jsonl`` name at the record's env steps.
"""

from __future__ import annotations

import copy
import json
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

from torch import nn

from common.config import Config
from common.metrics import LearnerMetrics
from common.run_dir import RunDir
from common.schedule import epsilon_schedule
from common.wire import RunStatus
from services.learner.best import BestCheckpoint
from services.learner.ddqn import DDQNLearner
from services.learner.tensorboard import ScalarLog

LOG_EVERY_STEPS = 250
"""Run env steps between metrics records."""

Evaluate = Callable[[nn.Module, int], dict[str, Any]]
"""Greedy evaluation of a network at a run's env steps: writes ``eval/`` and returns the
``eval/*`` figures (``eval/success``, ``eval/progress``, ``eval/worst_goal``,
``eval/per_goal``)."""


class RunRecorder:
    """Writes the metrics, evaluations and final summary of one run."""

    def __init__(
        self,
        cfg: Config,
        run: RunDir,
        evaluate: Evaluate | None,
        metrics: LearnerMetrics | None = None,
        background: bool = False,
        setup: Mapping[str, Any] | None = None,
        resumed: bool = False,
        best: BestCheckpoint | None = None,
    ) -> None:
        self.cfg, self.run, self.evaluate, self.best = cfg, run, evaluate, best
        self.setup = dict(setup or {})  # what the learner resolved: precision, threads
        self.epsilon = epsilon_schedule(cfg)
        self.metrics, self.background = metrics, background
        self.started = time.monotonic()
        self.last_log_steps = -1
        self.start_steps: int | None = None
        self.eval_every = cfg.eval.every_env_steps
        self.next_eval: int | None = None
        self.losses: list[float] = []
        self.meta_losses: list[float] = []
        self._eval_thread: threading.Thread | None = None
        self.target_reached: int | None = self._previous_target() if resumed else None
        self._finishing = False
        self.scalars = ScalarLog(run.path) if cfg.run.tensorboard else None

    def add_update(self, info: Mapping[str, float | int]) -> None:
        """Remember one update's TD losses (``DDQNLearner.update``'s figures) for the next
        record's means."""
        self.losses.append(float(info["loss"]))
        if "meta_loss" in info:
            self.meta_losses.append(float(info["meta_loss"]))

    def tick(self, status: RunStatus, learner: DDQNLearner) -> dict[str, Any] | None:
        """Log and evaluate when due; returns the record written, if any."""
        steps = status.env_steps
        if self.start_steps is None:
            self.start_steps = steps
            self.last_log_steps = steps
            every = self.eval_every
            self.next_eval = (steps // every + 1) * every if every else None
        if self.metrics is not None:
            self.metrics.run_env_steps.set(steps)
            self.metrics.epsilon.set(self.epsilon(steps))
            self.metrics.updates_per_env_step.set(self._ratio(learner, steps))
            self.metrics.run_env_steps_per_s.set(self._sps(steps))
        record = None
        if steps - self.last_log_steps >= LOG_EVERY_STEPS:
            record = self.log(status, learner)
        due = self.next_eval
        if due is not None and steps >= due and not status.finished and self.target_reached is None:
            while due <= steps:
                due += self.eval_every
            self.next_eval = due
            self.start_eval(learner.online, steps)
        return record

    def _sps(self, env_steps: int) -> float:
        start = self.start_steps if self.start_steps is not None else env_steps
        return (env_steps - start) / max(time.monotonic() - self.started, 1e-9)

    def _ratio(self, learner: DDQNLearner, env_steps: int) -> float:
        return learner.updates / max(env_steps - self.cfg.learner.learning_starts, 1)

    def log(self, status: RunStatus, learner: DDQNLearner) -> dict[str, Any]:
        """Append one metrics record now."""
        record = {
            "env_steps": status.env_steps,
            "episodes": status.episodes,
            "updates": learner.updates,
            "target_syncs": learner.target_syncs,
            "replay_episodes": status.stored_episodes,
            "charts/epsilon": round(self.epsilon(status.env_steps), 4),
            "charts/SPS": round(self._sps(status.env_steps), 2),
            "charts/updates_per_env_step": round(self._ratio(learner, status.env_steps), 4),
            "charts/success_rate": _fraction(status.recent_success),
            "charts/progress": _fraction(status.recent_progress),
            "losses/td_loss": _mean(self.losses),
            "goals/attempts": dict(status.goal_attempts),
            "goals/successes": dict(status.goal_successes),
            "subgoals/attempts": dict(status.subgoal_attempts),
            "subgoals/successes": dict(status.subgoal_successes),
        }
        if self.meta_losses:
            record["losses/meta_loss"] = _mean(self.meta_losses)
        self.losses.clear()
        self.meta_losses.clear()
        self.last_log_steps = status.env_steps
        self._record(record)
        return record

    def _record(self, record: dict[str, Any]) -> None:
        """Append a metrics record or an evaluation, also as TensorBoard scalars if on."""
        self.run.log(record)
        if self.scalars is not None:
            self.scalars.add(record)

    # -- evaluation ---------------------------------------------------------------------------
    def start_eval(self, model: nn.Module, env_steps: int) -> None:
        """Evaluate a snapshot of ``model`` at ``env_steps`` (skipped if one still runs)."""
        if self.evaluate is None:
            return
        if self._eval_thread is not None and self._eval_thread.is_alive():
            self.run.log(
                {
                    "event": "eval_skipped",
                    "env_steps": env_steps,
                    "reason": "the previous evaluation is still running",
                }
            )
            return
        snapshot = copy.deepcopy(model).cpu().requires_grad_(False)
        if not self.background:
            self._evaluate(snapshot, env_steps)
            return
        self._eval_thread = threading.Thread(
            target=self._evaluate, args=(snapshot, env_steps), name="run-eval", daemon=True
        )
        self._eval_thread.start()

    def wait_eval(self) -> None:
        """Wait for a running evaluation to finish."""
        if self._eval_thread is not None:
            self._eval_thread.join()

    def _evaluate(self, model: nn.Module, env_steps: int, final: bool = False) -> dict[str, Any]:
        assert self.evaluate is not None
        figures = self.evaluate(model, env_steps)
        self._record({"event": "eval", "env_steps": env_steps, **figures})
        if self.best is not None:
            self.best.offer(model, env_steps, figures["eval/success"])
        target = self.cfg.run.stop_at_success
        reached = target > 0 and figures["eval/success"] >= target
        if reached and not final and not self._finishing and self.target_reached is None:
            self.target_reached = env_steps
            self.run.log(
                {"event": "target_reached", "env_steps": env_steps, "stop_at_success": target}
            )
        if self.metrics is not None:
            self.metrics.eval_env_steps.set(env_steps)
            self.metrics.eval_success.labels(goal="all").set(figures["eval/success"])
            self.metrics.eval_progress.set(figures["eval/progress"])
            for goal, rate in figures["eval/per_goal"].items():
                self.metrics.eval_success.labels(goal=goal).set(rate)
        return figures

    # -- the end ------------------------------------------------------------------------------
    def finish(self, status: RunStatus, learner: DDQNLearner) -> dict[str, Any]:
        """The last record, a final evaluation and ``finished.json``; returns the summary,
        which says why the run stopped: ``target`` (``run.stop_at_success`` reached at
        ``target_env_steps``) or ``budget`` (``run.env_steps`` spent)."""
        self._finishing = True  # an evaluation still running counts no more
        target_reached = self.target_reached
        self.log(status, learner)
        self.wait_eval()
        final = (
            self._evaluate(copy.deepcopy(learner.online).cpu(), status.env_steps, final=True)
            if self.evaluate is not None
            else {}
        )
        summary = {
            "run": self.cfg.run.name,
            "seed": self.cfg.run.seed,
            "env_steps": status.env_steps,
            "episodes": status.episodes,
            "updates": learner.updates,
            "updates_per_env_step": round(self._ratio(learner, status.env_steps), 4),
            "wall_s": round(time.monotonic() - self.started, 1),
            **self.setup,
            **self._stop_record(target_reached),
            **final,
        }
        self.run.log({"event": "finished", **summary})
        self.run.finished.write_text(json.dumps(summary, indent=2) + "\n")
        self.close()
        return summary

    def close(self) -> None:
        """Close the TensorBoard event file, if one is open (also after an interrupt)."""
        if self.scalars is not None:
            self.scalars.close()
            self.scalars = None

    def _stop_record(self, target_reached: int | None) -> dict[str, Any]:
        if target_reached is None:
            return {"stop_reason": "budget"}
        return {
            "stop_reason": "target",
            "stop_at_success": self.cfg.run.stop_at_success,
            "target_env_steps": target_reached,
        }

    def _previous_target(self) -> int | None:
        """The env steps at which an earlier incarnation of this run reached a target that
        is still this run's (or a higher one), from its ``finished.json``; a resumed run
        that stopped there stops again at once."""
        try:
            done = json.loads(self.run.finished.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        target = self.cfg.run.stop_at_success
        if not isinstance(done, dict) or done.get("stop_reason") != "target" or target <= 0:
            return None
        reached, at = done.get("stop_at_success"), done.get("target_env_steps")
        if isinstance(reached, int | float) and reached >= target and isinstance(at, int):
            return at
        return None


def _fraction(value: float) -> float | None:
    return None if value < 0 else round(value, 4)


def _mean(values: list[float]) -> float | None:
    return round(sum(values) / len(values), 6) if values else None
