"""One log format: gspl's records at the chosen level, other libraries' at WARNING, and the
lifecycle lines `gspl up` reads (``announce``) whatever the level."""

from __future__ import annotations

import logging

import pytest

from common.logs import announce, setup_logging


@pytest.fixture(autouse=True)
def _restore_levels():
    yield
    setup_logging("test", "info")


def test_lifecycle_lines_show_at_any_level(capsys) -> None:
    setup_logging("learner", "error")
    logging.getLogger("services.learner.service").warning("hidden warning")
    announce("gspl learner ready: role=%s pid=%d", "learner", 7)
    lines = capsys.readouterr().err.splitlines()
    assert len(lines) == 1
    assert lines[0].endswith(" INFO learner: gspl learner ready: role=learner pid=7")


def test_our_level_applies_to_gspl_loggers_only(capsys) -> None:
    setup_logging("train", "debug")
    logging.getLogger("services.local.trainer").debug("ours")
    logging.getLogger("tensorboard").info("theirs")
    logging.getLogger("tensorboard").warning("their warning")
    err = capsys.readouterr().err
    assert "DEBUG train: ours" in err and "theirs" not in err and "their warning" in err
