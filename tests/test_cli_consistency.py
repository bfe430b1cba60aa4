"""The commands agree: one default preset, option choices listed from their registries,
`gspl eval --run`, `gspl --version`, `--out` folders made (or refused in one line) before
the work, and one log format at the level `--log-level` or GSPL_LOG_LEVEL sets."""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Iterator
from importlib.metadata import version
from typing import Any

import pytest
from typer.main import get_command
from typer.testing import CliRunner

from common.config import EVAL_POLICIES, METHOD_DEFAULTS, available_presets
from common.goal_graph import NOVEL_OBJECTS
from common.goal_sets import NAMED_GOAL_SETS
from common.logs import LEVEL_ENV, setup_logging
from services.cli.choices import DEFAULT_PRESET
from services.cli.main import app
from tests.test_cli_startup import loaded_modules

RUNNER = CliRunner()
LINE = re.compile(r"^\d{4}-\d\d-\d\d \d\d:\d\d:\d\d (?P<level>[A-Z]+) (?P<role>\S+): (?P<msg>.*)$")


def _commands(group: Any, path: tuple[str, ...] = ()) -> Iterator[tuple[str, Any]]:
    """(full name, command) of every command under ``group``, a (typer's) click group."""
    if hasattr(group, "commands"):
        for name, command in group.commands.items():
            yield from _commands(command, (*path, name))
    else:
        yield " ".join(path), group


COMMANDS = dict(_commands(get_command(app)))


def _option(command: str, name: str) -> Any:
    (param,) = [p for p in COMMANDS[command].params if p.name == name]
    return param


def _error_line(result) -> str:
    assert result.exit_code == 2, result.output
    (line,) = result.stderr.strip().splitlines()
    assert line.startswith("error: ") and "Traceback" not in result.output
    return line


@pytest.fixture(autouse=True)
def _log_level_restored(monkeypatch):
    """The level the callback exports for child processes does not outlive a test."""
    monkeypatch.setenv(LEVEL_ENV, "info")
    monkeypatch.delenv(LEVEL_ENV)
    yield
    setup_logging("pytest", "warning")


def test_every_preset_option_has_the_one_default():
    with_preset = {
        name: c for name, c in COMMANDS.items() if "preset" in {p.name for p in c.params}
    }
    assert {"train", "up", "actor", "learner", "replay", "config show", "bench cluster"} <= set(
        with_preset
    )
    assert {name: _option(name, "preset").default for name in with_preset} == dict.fromkeys(
        with_preset, DEFAULT_PRESET
    )
    assert DEFAULT_PRESET in available_presets()


@pytest.mark.parametrize(
    ("command", "option", "choices"),
    [
        ("train", "preset", available_presets()),
        ("up", "preset", available_presets()),
        ("train", "method", list(METHOD_DEFAULTS)),
        ("eval", "goals", ["all", "h<N>", "end<N>", "novel<N>", *NAMED_GOAL_SETS]),
        ("sim oracle", "goals", ["all", "h<N>", "end<N>", "novel<N>", *NAMED_GOAL_SETS]),
        ("eval", "policy", list(EVAL_POLICIES)),
        ("graph stats", "objects", list(NOVEL_OBJECTS)),
    ],
)
def test_option_help_lists_every_registered_choice(command, option, choices):
    help_text = _option(command, option).help
    assert all(choice in help_text for choice in choices), (help_text, choices)


def test_version_is_the_installed_package_and_loads_nothing_heavy():
    result = RUNNER.invoke(app, ["--version"])
    assert result.exit_code == 0 and result.stdout.strip() == f"gspl {version('gspl')}"
    assert loaded_modules("--version") == []


def test_eval_takes_a_run_name_or_a_checkpoint(tmp_path, monkeypatch):
    from services.cli import train_progress

    asked = []
    monkeypatch.setattr(
        train_progress, "run_evaluation", lambda request: (asked.append(request), ({}, "md"))[1]
    )
    latest = tmp_path / "r" / "checkpoints" / "latest.pt"
    latest.parent.mkdir(parents=True)
    latest.touch()
    goals = ["--max-height", "1"]
    ran = RUNNER.invoke(app, ["eval", "--run", "r", "--root", str(tmp_path), *goals])
    assert ran.exit_code == 0, ran.output
    assert asked[0].checkpoint == latest
    both = RUNNER.invoke(app, ["eval", "--run", "r", "--checkpoint", str(latest), *goals])
    neither = RUNNER.invoke(app, ["eval", *goals])
    for result in (both, neither):
        assert _error_line(result) == "error: give exactly one of --checkpoint CKPT or --run NAME"
    missing = RUNNER.invoke(app, ["eval", "--run", "none", "--root", str(tmp_path), *goals])
    assert "run 'none' has no checkpoint" in _error_line(missing)
    assert not (tmp_path / "none").exists()
    assert "plain folder name" in _error_line(RUNNER.invoke(app, ["eval", "--run", "a/b", *goals]))
    assert len(asked) == 1


def test_snapshot_makes_the_folder_of_its_out_file(tmp_path):
    out = tmp_path / "missing" / "dir" / "x.png"
    result = RUNNER.invoke(app, ["sim", "snapshot", "c__", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 0


@pytest.mark.parametrize(
    "args",
    [
        ["sim", "snapshot", "c__", "--out", "{file}/x.png"],
        ["eval", "--checkpoint", "{file}", "--max-height", "1", "--out", "{file}/eval"],
        ["report", "{tmp}", "--out", "{file}/report"],
        ["experiment", "{tmp}/grid.toml", "--dry-run", "--save-rates", "{file}/rates.json"],
        ["abstraction", "train", "--data", "{tmp}/none", "--out", "{file}/c.pt"],
        ["abstraction", "eval", "--data", "{tmp}/none", "--ckpt", "{file}", "--out", "{file}/r"],
        ["abstraction", "pose-noise", "--pairs", "5", "--out", "{file}/p.json"],
        ["abstraction", "act", "--ckpt", "{file}", "--max-height", "1", "--out", "{file}/a.json"],
    ],
)
def test_an_out_path_that_cannot_be_made_is_one_line_before_any_work(tmp_path, args):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    argv = [a.format(file=blocker, tmp=tmp_path) for a in args]
    option = next(args[i - 1] for i, arg in enumerate(args) if arg.startswith("{file}/"))
    assert _error_line(RUNNER.invoke(app, argv)).startswith(f"error: {option} {blocker}")


def test_log_lines_carry_time_level_and_role(capsys):
    setup_logging("learner", "info")
    setup_logging("learner", "info")  # idempotent: still one handler, one line a record
    logging.getLogger("services.learner.x").info("weights v%d published", 3)
    logging.getLogger("services.learner.x").debug("not shown at info")
    (line,) = capsys.readouterr().err.splitlines()
    match = LINE.match(line)
    assert match and match.group("level", "role", "msg") == (
        "INFO",
        "learner",
        "weights v3 published",
    )


def test_the_level_comes_from_the_option_else_the_environment(capsys, monkeypatch):
    monkeypatch.setenv(LEVEL_ENV, "error")
    setup_logging("actor-3")
    logging.getLogger("services.actor.x").warning("hidden")
    logging.getLogger("services.actor.x").error("shown")
    assert [LINE.match(x).group("msg") for x in capsys.readouterr().err.splitlines()] == ["shown"]
    with pytest.raises(ValueError, match="'loud'"):
        setup_logging("actor-3", "loud")


def test_log_level_option_is_checked_and_exported_to_child_processes():
    bad = RUNNER.invoke(app, ["--log-level", "loud", "graph", "stats"])
    assert _error_line(bad) == (
        "error: log level must be one of debug, info, warning, error, critical, got 'loud'"
    )
    ok = RUNNER.invoke(app, ["--log-level", "debug", "graph", "stats"])
    assert ok.exit_code == 0, ok.output
    assert os.environ[LEVEL_ENV] == "debug"  # what `gspl up` passes on to its processes
