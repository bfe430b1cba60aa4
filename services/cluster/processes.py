"""Child processes of a cluster: their command lines, logs, ports and lifecycle.

Every child is ``python -m services.cli.main <role> --run NAME <config flags>
--metrics-port P`` (actors add ``--id N``; all get ``--root`` when the spec has one: replay
and learner write ``runs/<name>/`` there, and every role reads the run's secret from it), in
its own process group so a Ctrl-C in the terminal reaches only the supervisor, which then
stops the children in order, and started through ``guard`` so that they get SIGTERM should
the supervisor die without stopping them. Its stdout and stderr are appended to
``runs/<name>/logs/<role>-<id>.log``; the metrics URL is read from the ready line every
service prints (``... metrics=<url> ...``), since a service takes the next free port
when its first one is busy. A spec with a ``ThreadPlan`` gives the learner and replay
their torch threads in ``GSPL_TORCH_THREADS`` (actors always take 1); every child starts
with the OpenMP defaults of ``common.thread_plan`` where the environment does not set them.
A spec with a ``LocalRouter`` adds the child ``router-0`` (``gspl router`` with the run's
users file); every other child then connects to it (``cluster.zenoh_router``) and logs in
with its role's credentials.
"""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
from collections import deque
from dataclasses import dataclass
from pathlib import Path

from common.bus import CREDENTIALS_ENV
from common.thread_plan import THREADS_ENV, ThreadPlan, apply_openmp_defaults
from services.cluster.cluster_file import ProcessRecord
from services.cluster.local_router import LocalRouter

ROLES = ("router", "replay", "learner", "actor")
READY_URL = re.compile(r"metrics=(http://\S+)")
TAIL_BYTES = 64 * 1024
"""Most of a log that ``Child.log_tail`` reads."""


@dataclass(frozen=True)
class LaunchSpec:
    """What every child of one cluster shares: the run and its configuration flags."""

    run: str
    preset: str | None = None
    config_file: Path | None = None
    overrides: tuple[str, ...] = ()
    root: Path | None = None  # runs folder (runs/<name>/: the run's files and its secret)
    python: str = sys.executable
    threads: ThreadPlan | None = None  # torch threads by role (run.torch_threads of each)
    router: LocalRouter | None = None  # a router every other process is a client of

    def environment(self, role: str) -> dict[str, str]:
        """What ``role`` adds to the environment: its planned torch threads, if planned,
        and its router credentials, if the cluster has a router."""
        env = {}
        if self.threads is not None and role in ("replay", "learner"):
            env[THREADS_ENV] = str(getattr(self.threads, role))
        if self.router is not None and role != "router":
            env[CREDENTIALS_ENV] = str(self.router.credentials(role))
        return env

    def argv(self, role: str, ident: int, metrics_port: int) -> list[str]:
        """The command line of ``role`` number ``ident``."""
        if role not in ROLES or (role == "router" and self.router is None):
            known = ROLES if self.router is not None else ROLES[1:]
            raise ValueError(f"unknown role {role!r}; expected one of {', '.join(known)}")
        args = [self.python, "-m", "services.cli.main", role, "--run", self.run]
        if self.router is not None and role == "router":
            args += ["--listen", self.router.listen, "--users", str(self.router.users_file)]
            args += ["--max-message-bytes", str(self.router.max_message_bytes)]
            return [*args, "--metrics-port", str(metrics_port)]
        if role == "actor":
            args += ["--id", str(ident)]
        if self.preset is not None:
            args += ["--preset", self.preset]
        if self.config_file is not None:
            args += ["--config", str(self.config_file)]
        for override in self.overrides:
            args += ["--set", override]
        if self.router is not None:
            args += ["--set", f"cluster.zenoh_router={self.router.listen}"]
        if self.root is not None:
            args += ["--root", str(self.root)]
        return [*args, "--metrics-port", str(metrics_port)]


def port_is_free(port: int) -> bool:
    """True if a TCP server could bind ``port`` on every interface now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        try:
            sock.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


def next_free_port(first: int, taken: set[int]) -> int:
    """The lowest port >= ``first`` that is neither in ``taken`` nor bound by anyone."""
    for port in range(first, 65536):
        if port not in taken and port_is_free(port):
            return port
    raise OSError(f"no free TCP port from {first}")


BENCH_PORT = 17447
"""Where benchmarks and soaks look for a free Zenoh port (away from ``make up``'s 7447)."""


def free_loopback_endpoint(first: int = BENCH_PORT) -> str:
    """A Zenoh endpoint on loopback at the lowest free port from ``first``."""
    return f"tcp/127.0.0.1:{next_free_port(first, set())}"


class Child:
    """One supervised process; restarted by the supervisor under the same role, id and port."""

    def __init__(
        self, spec: LaunchSpec, role: str, ident: int, port: int, log_dir: Path, cwd: Path
    ) -> None:
        self.spec, self.role, self.ident, self.port = spec, role, ident, port
        self.log_path = log_dir / f"{role}-{ident}.log"
        self.cwd = cwd
        self.proc: subprocess.Popen[bytes] | None = None
        self.restarts = 0
        self.crash_streak = 0
        self.started_at = 0.0
        self.restart_at: float | None = None
        self.stopping_since: float | None = None
        self.exits: deque[float] = deque()  # when it exited unasked (monotonic), recent ones
        self.metrics_url = ""
        self._log_offset = 0

    @property
    def name(self) -> str:
        """``role-id``, as in the log file name."""
        return f"{self.role}-{self.ident}"

    @property
    def pid(self) -> int:
        """The pid of the current process (0 when none runs)."""
        return self.proc.pid if self.proc is not None and self.proc.poll() is None else 0

    def start(self, now: float) -> None:
        """Start (or restart) the process."""
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with self.log_path.open("ab") as log:
            self._log_offset = log.tell()
            env = {**os.environ, "PYTHONUNBUFFERED": "1", **self.spec.environment(self.role)}
            apply_openmp_defaults(env)
            guard = [sys.executable, "-m", "services.cluster.guard", str(os.getpid())]
            self.proc = subprocess.Popen(
                [*guard, *self.spec.argv(self.role, self.ident, self.port)],
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                cwd=self.cwd,
                env=env,
                process_group=0,
            )
        self.started_at, self.restart_at, self.stopping_since = now, None, None
        self.metrics_url = ""

    def poll(self) -> int | None:
        """The exit code once the process has ended, else None (also reads the ready line)."""
        if self.proc is None:
            return None
        code = self.proc.poll()
        if not self.metrics_url:
            self._read_ready_line()
        return code

    def signal(self, sig: signal.Signals) -> None:
        """Send ``sig`` to the process if it still runs."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)

    def terminate(self, now: float) -> None:
        """Ask the process to stop (SIGTERM) and never restart it."""
        self.stopping_since, self.restart_at = now, None
        self.signal(signal.SIGTERM)

    def state(self) -> str:
        """starting | running | backoff | stopping | exited."""
        if self.proc is None or self.proc.poll() is not None:
            return "backoff" if self.restart_at is not None else "exited"
        if self.stopping_since is not None:
            return "stopping"
        return "running" if self.metrics_url else "starting"

    def record(self, zenoh: str) -> ProcessRecord:
        """This process as a ``cluster.json`` record."""
        return ProcessRecord(
            role=self.role,
            id=self.ident,
            pid=self.pid,
            metrics_url=self.metrics_url,
            zenoh=zenoh,
            restarts=self.restarts,
            state=self.state(),
            log=str(self.log_path),
        )

    def log_tail(self, lines: int) -> list[str]:
        """The last ``lines`` lines the current (or last) process wrote to its log (from
        its last ``TAIL_BYTES`` at most)."""
        return self._own_output(TAIL_BYTES).splitlines()[-lines:]

    def _own_output(self, at_most: int | None = None) -> str:
        """What the current (or last) process wrote to its log, or its last ``at_most``
        bytes."""
        try:
            with self.log_path.open("rb") as log:
                end = log.seek(0, os.SEEK_END)
                start = self._log_offset if at_most is None else end - at_most
                log.seek(max(self._log_offset, start))
                return log.read().decode(errors="replace")
        except FileNotFoundError:
            return ""

    def _read_ready_line(self) -> None:
        match = READY_URL.search(self._own_output())
        if match:
            self.metrics_url = match.group(1)
