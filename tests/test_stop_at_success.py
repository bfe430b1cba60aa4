"""``run.stop_at_success``: both runners end at the first evaluation at or above it, through
the same end as at the budget (final checkpoint, ``finished.json``, summary), and say why
they stopped. The evaluation is replaced by a scripted one, so the stop is exact."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from typing import Any

import pytest
import torch
from prometheus_client import CollectorRegistry

from common.config import load_config
from common.goal_graph import default_graph
from common.hardware import cpu_identity
from common.metrics import LearnerMetrics
from common.run_dir import RunDir
from common.run_secret import RunKeys
from common.wire import RunStatus
from services.learner.service import LearnerService
from services.local.trainer import LocalTrainer

TINY = [
    "run.env_steps=400",
    "learner.learning_starts=16",
    "learner.updates_per_env_step=0.1",
    "learner.batch_size=4",
    "model.width=0.0625",
    "env.num_envs=1",
    "run.torch_threads=1",
    "eval.every_env_steps=40",
    "eval.trials=1",
]


def scripted(successes: list[float], calls: list[int]) -> Any:
    """An evaluation that returns the next scripted success rate at each call."""
    rates: Iterator[float] = iter(successes)

    def evaluate(model: torch.nn.Module, env_steps: int) -> dict[str, Any]:
        calls.append(env_steps)
        rate = next(rates, 1.0)
        return {
            "eval/success": rate,
            "eval/progress": rate,
            "eval/worst_goal": "c_c",
            "eval/per_goal": {"c_c": rate},
        }

    return evaluate


def test_the_trainer_stops_at_the_first_evaluation_at_the_target(tmp_path) -> None:
    cfg = load_config("smoke", overrides=[*TINY, "run.stop_at_success=0.9"])
    run = RunDir("s", tmp_path)
    trainer = LocalTrainer(cfg, run)
    calls: list[int] = []
    trainer.recorder.evaluate = scripted([0.5, 0.85, 0.9], calls)
    try:
        summary = trainer.train()
    finally:
        trainer.close()
    # three periodic evaluations (the third reaches 0.9), then the final one
    assert len(calls) == 4 and calls[0] >= 40 and calls[2] < 400
    assert summary["stop_reason"] == "target"
    assert summary["target_env_steps"] == calls[2]
    assert calls[2] <= summary["env_steps"] < 400
    assert json.loads(run.finished.read_text()) == summary
    assert run.latest_checkpoint.exists()
    events = [r["event"] for r in run.read_metrics() if "event" in r]
    assert events.count("target_reached") == 1 and events[-1] == "finished"
    assert summary["precision"] in ("fp32", "bf16") and summary["torch_threads"] == 1


def test_the_trainer_runs_its_budget_when_the_target_is_off(tmp_path) -> None:
    cfg = load_config("smoke", overrides=[*TINY, "run.env_steps=120"])
    trainer = LocalTrainer(cfg, RunDir("b", tmp_path))
    trainer.recorder.evaluate = scripted([1.0, 1.0], [])
    try:
        summary = trainer.train()
    finally:
        trainer.close()
    assert summary["stop_reason"] == "budget" and summary["env_steps"] >= 120
    assert "target_env_steps" not in summary


def test_a_final_evaluation_at_the_target_leaves_a_budget_run_a_budget_run(tmp_path) -> None:
    cfg = load_config("smoke", overrides=[*TINY, "run.env_steps=100", "run.stop_at_success=0.9"])
    run = RunDir("f", tmp_path)
    trainer = LocalTrainer(cfg, run)
    calls: list[int] = []
    trainer.recorder.evaluate = scripted([0.0, 0.0, 1.0], calls)  # two periodic, then final
    try:
        summary = trainer.train()
    finally:
        trainer.close()
    assert len(calls) == 3 and summary["eval/success"] == 1.0
    assert summary["stop_reason"] == "budget"
    assert not [r for r in run.read_metrics() if r.get("event") == "target_reached"]


def test_a_run_resumed_after_its_target_stops_again_at_once(tmp_path) -> None:
    sets = [*TINY, "run.stop_at_success=0.9"]
    run = RunDir("r", tmp_path)
    first = LocalTrainer(load_config("smoke", overrides=sets), run)
    first.recorder.evaluate = scripted([0.95], [])
    try:
        done = first.train()
    finally:
        first.close()
    again = LocalTrainer(load_config("smoke", overrides=sets), run, resume=True)
    calls: list[int] = []
    again.recorder.evaluate = scripted([0.0], calls)
    try:
        resumed = again.train()
    finally:
        again.close()
    assert resumed["stop_reason"] == "target"
    assert resumed["target_env_steps"] == done["target_env_steps"]
    assert len(calls) == 1  # the final evaluation only
    assert done["env_steps"] <= resumed["env_steps"] < 400  # one round, not the budget


def test_a_target_needs_periodic_evaluations() -> None:
    with pytest.raises(ValueError, match="run.stop_at_success: needs periodic evaluations"):
        load_config("smoke", overrides=["run.stop_at_success=0.9", "eval.every_env_steps=0"])


def status(env_steps: int) -> RunStatus:
    return RunStatus(env_steps, env_steps // 4, 10, env_steps, 0, False, 0.5, 0.5, {}, {}, {}, {})


def test_the_learner_service_finishes_the_run_at_the_target(tmp_path) -> None:
    """No replay, no session: the loop sees a status, evaluates in the background, and the
    evaluation that reaches the target ends the run with ``finished.json``."""
    cfg = load_config("smoke", overrides=[*TINY, "run.stop_at_success=0.95", "run.name=c"])
    run = RunDir("c", tmp_path)
    calls: list[int] = []
    registry = CollectorRegistry()
    service = LearnerService(
        cfg,
        run,
        default_graph(),
        LearnerMetrics(registry),
        torch.device("cpu"),
        scripted([0.9, 0.95], calls),
        key=RunKeys.generate("c"),
    )
    stop = threading.Event()
    timer = threading.Timer(60.0, stop.set)  # a failing test ends, not hangs
    timer.start()
    try:
        steps = iter(range(50, 10_000, 50))

        def feed() -> None:
            while not stop.is_set() and not run.finished.exists():
                service.status = status(next(steps))
                stop.wait(0.05)

        feeder = threading.Thread(target=feed, daemon=True)
        feeder.start()
        assert service.run(stop) is True
    finally:
        stop.set()
        timer.cancel()
        service.close()
    summary = json.loads(run.finished.read_text())
    assert summary["stop_reason"] == "target" and summary["target_env_steps"] == calls[1]
    assert len(calls) == 3  # two periodic evaluations, then the final one
    assert run.latest_checkpoint.exists()
    # the resolved precision is recorded where a user looks, the same everywhere
    chosen = summary["precision"]
    assert registry.get_sample_value("gspl_learner_threads") == summary["torch_threads"] >= 1
    labels = {"precision": chosen, "source": summary["precision_source"]}
    assert registry.get_sample_value("gspl_learner_precision", labels) == 1.0
    for precision, rate in summary["precision_rates"].items():
        name = "gspl_learner_precision_updates_per_s"
        got = registry.get_sample_value(name, {"precision": precision})
        assert got == pytest.approx(rate, rel=1e-3)
    (event,) = [r for r in run.read_metrics() if r.get("event") == "precision"]
    assert event["precision"] == chosen and event["precision_source"] == summary["precision_source"]
    assert event["torch_threads"] == summary["torch_threads"]
    assert event["cpu"] == summary["cpu"] == cpu_identity().describe()


@pytest.mark.parametrize("bad", ["-0.1", "1.5"])
def test_a_target_outside_0_1_is_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="run.stop_at_success: must be in"):
        load_config("smoke", overrides=[f"run.stop_at_success={bad}", "eval.every_env_steps=50"])


def test_the_cpu_preset_stops_at_95_percent_and_the_paper_preset_runs_its_budget() -> None:
    assert load_config("cpu").run.stop_at_success == 0.95
    assert load_config("paper").run.stop_at_success == 0.0
