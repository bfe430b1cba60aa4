"""`gspl train --tensorboard` writes TensorBoard scalars beside metrics.jsonl: the numbers of
its metrics records and evaluations, under the same names, at the same env steps."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from typer.testing import CliRunner

from services.cli.main import app
from services.learner import run_record
from services.learner import tensorboard as tb_writer
from tests.tiny_run import TINY

RUNNER = CliRunner()


def _numbers(record: dict) -> dict[str, float]:
    """The record's numbers (not the time the run log adds), and its maps' as ``name/key``."""
    found: dict[str, float] = {}
    for k, v in record.items():
        if isinstance(v, dict):
            found.update({f"{k}/{sub}": float(x) for sub, x in v.items() if _number(x)})
        elif k not in ("env_steps", "time") and _number(v):
            found[k] = float(v)
    return found


def _number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


def _expected(metrics: Path) -> dict[str, list[tuple[int, float]]]:
    """(env steps, value) of every number of the metrics records and evaluations."""
    series: dict[str, list[tuple[int, float]]] = {}
    for line in metrics.read_text().splitlines():
        record = json.loads(line)
        if record.get("event", "eval") == "eval":
            for key, value in _numbers(record).items():
                series.setdefault(key, []).append((record["env_steps"], value))
    return series


def test_train_writes_the_metrics_as_tensorboard_scalars(tmp_path, monkeypatch):
    monkeypatch.setattr(run_record, "LOG_EVERY_STEPS", 16)  # a few records in 48 steps
    sets = [arg for override in [*TINY, "eval.every_env_steps=24"] for arg in ("--set", override)]
    args = ["train", "--preset", "smoke", "--run", "tb", "--root", str(tmp_path), "--tensorboard"]
    result = RUNNER.invoke(app, [*args, *sets])
    assert result.exit_code == 0, result.output
    run = tmp_path / "tb"
    assert list(run.glob("events.out.tfevents.*"))
    events = EventAccumulator(str(run))
    events.Reload()
    expected = _expected(run / "metrics.jsonl")
    assert {"charts/SPS", "losses/td_loss", "eval/success", "eval/per_goal/c_c"} <= set(expected)
    assert set(events.Tags()["scalars"]) == set(expected)
    for tag, points in expected.items():
        got = [(e.step, e.value) for e in events.Scalars(tag)]
        assert [step for step, _ in got] == [step for step, _ in points], tag
        assert [value for _, value in got] == pytest.approx([v for _, v in points]), tag


def test_a_run_without_it_writes_no_event_file(tmp_path):
    sets = [arg for override in TINY for arg in ("--set", override)]
    args = ["train", "--preset", "smoke", "--run", "plain", "--root", str(tmp_path), *sets]
    assert RUNNER.invoke(app, args).exit_code == 0
    assert not list((tmp_path / "plain").glob("events.out.tfevents.*"))


def test_tensorboard_without_the_package_is_one_line_error_before_any_work(tmp_path, monkeypatch):
    monkeypatch.setattr(tb_writer, "find_spec", lambda name: None)
    for command in ("train", "up"):
        args = [command, "--preset", "smoke", "--run", "x", "--root", str(tmp_path)]
        result = RUNNER.invoke(app, [*args, "--tensorboard"])
        assert result.exit_code == 2, result.output
        assert result.stderr.strip().splitlines() == [
            "error: run.tensorboard needs the tensorboard package: pip install -e '.[tensorboard]'"
        ]
        assert not (tmp_path / "x").exists()
