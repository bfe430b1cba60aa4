"""Helpers for the tests that start real gspl processes: ports, logs, polling, cleanup."""

from __future__ import annotations

import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from typing import TypeVar

from common.metrics import scrape

T = TypeVar("T")
POLL_S = 0.25


_GIVEN: set[int] = set()
"""Ports ``free_port`` handed out in this process: the kernel may offer a just-closed port
again at once, so two calls for two listeners of one test could otherwise collide."""


def free_port() -> int:
    """A TCP port nobody listens on right now, and not handed out before by this process."""
    while True:
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
            sock.bind(("127.0.0.1", 0))
            port = sock.getsockname()[1]
        if port not in _GIVEN:
            _GIVEN.add(port)
            return port


def gspl(*args: str) -> list[str]:
    """The command line of ``gspl <args>`` with this interpreter."""
    return [sys.executable, "-m", "services.cli.main", *args]


class Proc:
    """A started process with its output in a log file."""

    def __init__(self, argv: list[str], log: Path, cwd: Path) -> None:
        self.log = log
        with log.open("wb") as out:
            self.popen = subprocess.Popen(
                argv,
                stdin=subprocess.DEVNULL,
                stdout=out,
                stderr=subprocess.STDOUT,
                cwd=cwd,
                env={**os.environ, "PYTHONUNBUFFERED": "1"},
                process_group=0,
            )

    def text(self) -> str:
        """Everything the process has written so far."""
        return self.log.read_text(errors="replace")

    def alive(self) -> bool:
        """True while the process runs."""
        return self.popen.poll() is None

    def stop(self, timeout: float = 20.0) -> int:
        """SIGTERM, wait, then SIGKILL the process group; the exit code."""
        if self.alive():
            self.popen.send_signal(signal.SIGTERM)
            try:
                return self.popen.wait(timeout)
            except subprocess.TimeoutExpired:
                pass
        kill_group(self.popen.pid)
        return self.popen.wait()


def kill_group(pid: int) -> None:
    """SIGKILL the process group led by ``pid`` if it still exists."""
    with suppress(ProcessLookupError, PermissionError):
        os.killpg(pid, signal.SIGKILL)


def running(pid: int) -> bool:
    """True if ``pid`` exists and is not a zombie."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rpartition(")")[2].split()[0] != "Z"


def kill_cluster(run_path: Path) -> None:
    """SIGKILL every process a leftover ``cluster.json`` lists (after a failed test)."""
    path = run_path / "cluster.json"
    if not path.exists():
        return
    doc = json.loads(path.read_text())
    for pid in [doc["supervisor_pid"], *(p["pid"] for p in doc["processes"])]:
        if pid > 0 and running(pid):
            with suppress(ProcessLookupError, PermissionError):
                os.kill(pid, signal.SIGKILL)


@contextmanager
def processes(folder: Path) -> Iterator[Callable[[str, list[str]], Proc]]:
    """A ``start(name, argv)`` function; every process it started is stopped on exit."""
    started: list[Proc] = []

    def start(name: str, argv: list[str]) -> Proc:
        proc = Proc(argv, folder / f"{name}.log", folder)
        started.append(proc)
        return proc

    try:
        yield start
    finally:
        for proc in reversed(started):
            proc.stop()


def wait_for(
    what: str,
    probe: Callable[[], T | None],
    timeout: float,
    logs: Callable[[], str] = lambda: "",
) -> T:
    """Poll ``probe`` until it returns something other than None/False; fail after
    ``timeout`` seconds with ``what`` and the logs."""
    deadline = time.monotonic() + timeout
    last: T | None = None
    while time.monotonic() < deadline:
        last = probe()
        if last is not None and last is not False:
            return last
        time.sleep(POLL_S)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}\n{logs()[-4000:]}")


def metric(url: str, name: str) -> float | None:
    """One sample of a /metrics page (None if absent or the process does not answer)."""
    try:
        return scrape(url, timeout=1.0).get(name)
    except OSError:
        return None


def metrics_url(proc: Proc) -> str | None:
    """The metrics URL from a process's ready line, once printed."""
    match = re.search(r"ready: .*metrics=(\S+)", proc.text())
    return match.group(1) if match else None


def acting_version(text: str) -> list[int]:
    """Weights versions an actor log says it started acting with, in order."""
    return [int(v) for v in re.findall(r"acting with weights version (\d+)", text)]
