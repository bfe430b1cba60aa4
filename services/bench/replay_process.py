"""A real ``gspl replay`` process for the benchmarks that load it from outside."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from common.config import Config
from common.run_secret import create_secret
from common.thread_plan import apply_openmp_defaults
from services.cluster.processes import READY_URL, next_free_port

START_TIMEOUT_S = 90.0
STOP_TIMEOUT_S = 20.0
POLL_S = 0.05


def wait_until(ready: Callable[[], bool], timeout: float, what: str) -> None:
    """Return once ``ready()``; TimeoutError naming ``what`` after ``timeout`` seconds."""
    deadline = time.monotonic() + timeout
    while not ready():
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {what} within {timeout:.0f} s")
        time.sleep(POLL_S)


class ReplayProcess:
    """``gspl replay`` for ``cfg``'s run in the runs folder ``root`` (its key pairs made
    there, as ``gspl up`` does), on a free metrics port, its output in ``root/replay.log``;
    ready (its metrics URL read from the ready line) once constructed."""

    def __init__(self, cfg: Config, root: Path, sets: list[str], preset: str) -> None:
        self.log = root / "replay.log"
        run, port = cfg.run.name, next_free_port(cfg.cluster.metrics_port, set())
        create_secret(root / run)
        argv = [sys.executable, "-m", "services.cli.main", "replay", "--run", run]
        argv += ["--preset", preset, "--root", str(root), "--metrics-port", str(port)]
        argv += [arg for s in sets for arg in ("--set", s)]
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        apply_openmp_defaults(env)
        with self.log.open("wb") as out:
            self.proc = subprocess.Popen(
                argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT, env=env
            )
        try:
            self.url = self._wait_ready()
        except BaseException:
            self.stop()
            raise

    def _wait_ready(self) -> str:
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            text = self.log.read_text(errors="replace")
            if match := READY_URL.search(text):
                return match.group(1)
            if self.proc.poll() is not None:
                raise RuntimeError(f"replay exited before it was ready:\n{text[-2000:]}")
            time.sleep(0.1)
        raise TimeoutError(f"replay not ready in {START_TIMEOUT_S:.0f} s (see {self.log})")

    def stop(self) -> None:
        """SIGTERM, then SIGKILL after ``STOP_TIMEOUT_S``."""
        self.proc.terminate()
        try:
            self.proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
