"""One log format for every gspl process: ``time LEVEL role: message`` lines on stderr.

Modules log with ``log = logging.getLogger(__name__)``; a process calls ``setup_logging``
once it knows its role. The level comes from the call, else ``GSPL_LOG_LEVEL`` (which
processes started by ``gspl up`` inherit), else INFO.
"""

from __future__ import annotations

import logging
import os
import sys
from typing import TextIO

LEVEL_ENV = "GSPL_LOG_LEVEL"
LEVELS = ("debug", "info", "warning", "error", "critical")
"""The accepted levels, in any case."""
FORMAT = "%(asctime)s %(levelname)s {role}: %(message)s"
DATE_FORMAT = "%Y-%m-%d %H:%M:%S"
OUR_PACKAGES = ("common", "services")
"""The loggers the level applies to; the root logger stays at WARNING."""
_ANNOUNCE = logging.getLogger("gspl.announce")
_ANNOUNCE.setLevel(logging.INFO)


class _StderrHandler(logging.StreamHandler):
    """A handler writing to the ``sys.stderr`` of the moment (a test may swap it)."""

    def __init__(self) -> None:
        logging.Handler.__init__(self)

    @property
    def stream(self) -> TextIO:  # type: ignore[override]
        return sys.stderr


def parse_level(text: str) -> int:
    """The ``logging`` level named ``text``; ValueError naming a bad one."""
    if text.lower() not in LEVELS:
        raise ValueError(f"log level must be one of {', '.join(LEVELS)}, got {text!r}")
    return logging.getLevelNamesMapping()[text.upper()]


def setup_logging(role: str, level: str | None = None) -> None:
    """Send log records to stderr as ``time LEVEL role: message``: gspl's at ``level``,
    else ``GSPL_LOG_LEVEL``, else INFO; other libraries' at WARNING. Idempotent: a later
    call sets the role and level of the same handler. Raises ValueError naming a bad
    level."""
    number = parse_level(level if level is not None else os.environ.get(LEVEL_ENV) or "info")
    root = logging.getLogger()
    handler = next((h for h in root.handlers if isinstance(h, _StderrHandler)), None)
    if handler is None:
        handler = _StderrHandler()
        root.addHandler(handler)
    handler.setFormatter(
        logging.Formatter(FORMAT.format(role=role.replace("%", "%%")), DATE_FORMAT)
    )
    root.setLevel(logging.WARNING)  # other libraries' chatter stays out
    for package in OUR_PACKAGES:
        logging.getLogger(package).setLevel(number)


def announce(message: str, *args: object) -> None:
    """Log a lifecycle line (ready, finished, stopped) that ``gspl up`` and the tests read:
    at INFO, shown whatever the level."""
    _ANNOUNCE.info(message, *args)
