"""The supervisor behind ``gspl up``: starts replay, learner and N actors, restarts crashed
ones with backoff, follows scale requests and keeps ``cluster.json`` current.

Restart rule: a process that exits without being asked to is started again after
``restart_delay(streak)`` seconds, 1 s doubling per consecutive crash up to 30 s; the
streak resets once a process has run ``STABLE_S`` seconds. Giving up: a process is
restarted at most ``max_restarts`` times within any ``restart_window_s`` seconds
(``cluster.max_restarts``, ``cluster.restart_window_s``); the exit after that sets
``gave_up`` (which process, its exit code, its last log lines), restarts nothing and
tells ``gspl up`` to stop the run. Scaling: ``scale.json`` (see
``cluster_file``) is checked every tick; new actors take the lowest free ids, removed
ones are the highest ids, stopped with SIGTERM and not restarted. Stopping: actors first
(so they can flush their episodes), then the learner (it checkpoints), then replay, each
group SIGTERMed and given ``STOP_TIMEOUT_S`` before SIGKILL. The end: once the learner
exits 0 having written ``finished.json`` (the run reached ``run.stop_at_success`` or spent
its env-step budget, and was evaluated), ``finished`` is set and nothing is restarted.
Before the first process starts, the run's key pairs are made if absent
(``run_secret.ensure_secret``): the learner signs its weights and replay its replies, and
the others check them. With a router in the spec, its credentials are made if absent and
the router starts first; the other processes start once it has printed its ready line
(a router restarted later is found again by its clients, which reconnect by themselves).
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from common.config import ClusterConfig
from common.run_secret import ensure_secret
from services.cluster.cluster_file import (
    ClusterState,
    read_scale,
    remove_cluster,
    write_cluster,
)
from services.cluster.processes import Child, LaunchSpec, next_free_port

BACKOFF_MIN_S = 1.0
BACKOFF_MAX_S = 30.0
STABLE_S = 60.0
STOP_TIMEOUT_S = 15.0
STOP_ORDER = ("actor", "learner", "replay", "router")
FINISHED_FILE = "finished.json"
TAIL_LINES = 20
"""Log lines of a process given up on that ``GaveUp`` keeps."""


def restart_delay(streak: int) -> float:
    """Seconds before restarting a process after its ``streak``-th consecutive crash."""
    if streak < 1:
        raise ValueError(f"crash streak must be >= 1, got {streak}")
    return min(BACKOFF_MAX_S, BACKOFF_MIN_S * 2.0 ** (streak - 1))


@dataclass(frozen=True)
class GaveUp:
    """A process that exited more than ``max_restarts`` times within ``window_s``."""

    name: str
    exit_code: int
    exits: int
    window_s: float
    log: Path
    log_tail: tuple[str, ...]

    def describe(self) -> str:
        """What happened and the process's last log lines, for the terminal."""
        lines = [
            f"{self.name} exited {self.exits} times within {self.window_s:g} s (last exit code "
            f"{self.exit_code}); not restarting it, stopping the run",
            f"last lines of {self.log}:",
            *(f"  {line}" for line in self.log_tail),
        ]
        return "\n".join(lines)


class Supervisor:
    """The processes of one run, started from ``cwd`` (where ``runs/`` lives)."""

    def __init__(
        self,
        spec: LaunchSpec,
        run_path: Path,
        actors: int,
        first_port: int,
        zenoh: str,
        cwd: Path | None = None,
        log: Callable[[str], None] = lambda _: None,
        max_restarts: int = ClusterConfig.max_restarts,
        restart_window_s: float = ClusterConfig.restart_window_s,
    ) -> None:
        if actors < 0:
            raise ValueError(f"actor count must be >= 0, got {actors}")
        if max_restarts < 0 or restart_window_s <= 0:
            raise ValueError(
                f"need max_restarts >= 0 and restart_window_s > 0, "
                f"got {max_restarts} and {restart_window_s}"
            )
        self.max_restarts, self.restart_window_s = max_restarts, restart_window_s
        self.spec, self.run_path, self.zenoh = spec, run_path, zenoh
        self.cwd = cwd or Path.cwd()
        self.log = log
        self.actors_target = actors
        self.first_port = first_port
        self.children: list[Child] = []
        self.retiring: list[Child] = []
        self.started = time.time()
        self.finished = False
        self.gave_up: GaveUp | None = None
        self._waiting_for_router = False
        self._dirty = True

    # -- lifecycle ------------------------------------------------------------------------------
    def start(self) -> None:
        """Make the run's keys if absent, then start replay, the learner and the actors
        (dropping files a killed run left); raises SecretError for an unusable key."""
        ensure_secret(self.run_path)
        remove_cluster(self.run_path)
        self.started = time.time()
        if self.spec.router is not None:
            self.spec.router.ensure_credentials()
            self._launch("router", 0, time.monotonic())
            self._waiting_for_router = True
        else:
            self._launch_services(time.monotonic())
        self.write()

    def tick(self) -> None:
        """Restart what crashed, follow scale requests, reap retired actors, write the file."""
        now = time.monotonic()
        if not self._waiting_for_router:
            self._follow_scale(now)
        elif self.children[0].state() == "running":  # the router is ready: the rest start
            self._waiting_for_router = False
            self._launch_services(now)
        for child in self.children:
            self._watch(child, now)
        for child in list(self.retiring):
            if child.poll() is not None:
                self.retiring.remove(child)
                self._dirty = True
            elif child.stopping_since is not None and now - child.stopping_since > STOP_TIMEOUT_S:
                child.signal(signal.SIGKILL)
        if self._dirty:
            self.write()

    def stop(self) -> None:
        """Stop every process: actors, the learner, replay, then the router; remove the files."""
        for role in STOP_ORDER:
            group = [c for c in self.children + self.retiring if c.role == role]
            now = time.monotonic()
            for child in group:
                child.terminate(now)
            deadline = now + STOP_TIMEOUT_S
            for child in group:
                proc = child.proc
                if proc is None:
                    continue
                try:
                    proc.wait(max(0.0, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    self.log(f"{child.name} did not stop in {STOP_TIMEOUT_S:.0f} s: SIGKILL")
                    proc.kill()
                    proc.wait()
        self.children.clear()
        self.retiring.clear()
        remove_cluster(self.run_path)

    # -- state ----------------------------------------------------------------------------------
    def state(self) -> ClusterState:
        """The cluster as ``cluster.json`` describes it."""
        return ClusterState(
            run=self.spec.run,
            supervisor_pid=os.getpid(),
            zenoh=self.zenoh,
            actors_target=self.actors_target,
            started=self.started,
            updated=time.time(),
            processes=[c.record(self.zenoh) for c in self.children + self.retiring],
        )

    def write(self) -> None:
        """Write ``cluster.json`` now."""
        write_cluster(self.run_path, self.state())
        self._dirty = False

    @property
    def restarts(self) -> int:
        """Restarts of every process so far."""
        return sum(c.restarts for c in self.children)

    def actors(self) -> list[Child]:
        """The actor processes meant to run (retiring ones excluded)."""
        return [c for c in self.children if c.role == "actor"]

    # -- internals ------------------------------------------------------------------------------
    def _launch_services(self, now: float) -> None:
        for role in ("replay", "learner"):
            self._launch(role, 0, now)
        for ident in range(self.actors_target):
            self._launch("actor", ident, now)

    def _launch(self, role: str, ident: int, now: float) -> None:
        taken = {c.port for c in self.children + self.retiring}
        port = next_free_port(max(self.first_port, max(taken, default=0) + 1), taken)
        child = Child(self.spec, role, ident, port, self.run_path / "logs", self.cwd)
        child.start(now)
        self.children.append(child)
        self._dirty = True
        self.log(f"started {child.name} (pid {child.pid}, metrics port {port})")

    def _watch(self, child: Child, now: float) -> None:
        had_url = bool(child.metrics_url)
        code = child.poll()
        if child.metrics_url and not had_url:
            self._dirty = True
        if child.restart_at is not None:
            if now >= child.restart_at:
                child.restarts += 1
                child.start(now)
                self._dirty = True
                self.log(f"restarted {child.name} (pid {child.pid}, restart {child.restarts})")
            return
        if code is None or child.proc is None:
            return
        if child.role == "learner" and code == 0 and self._finished_since_start():
            child.proc = None
            self.finished = True
            self._dirty = True
            self.log(f"{child.name} finished the run: {self.run_path / FINISHED_FILE}")
            return
        ran = now - child.started_at
        if self._exhausted(child, now):
            self.gave_up = GaveUp(
                child.name,
                code,
                len(child.exits),
                self.restart_window_s,
                child.log_path,
                tuple(child.log_tail(TAIL_LINES)),
            )
            child.proc = None
            self._dirty = True
            self.log(f"{child.name} exited ({code}) after {ran:.1f} s; giving up on it")
            return
        child.crash_streak = 1 if ran >= STABLE_S else child.crash_streak + 1
        delay = restart_delay(child.crash_streak)
        child.restart_at = now + delay
        child.proc = None
        self._dirty = True
        self.log(f"{child.name} exited ({code}) after {ran:.1f} s; restart in {delay:.0f} s")

    def _exhausted(self, child: Child, now: float) -> bool:
        """Count an exit of ``child``; True once it has exited more than ``max_restarts``
        times within the last ``restart_window_s``."""
        child.exits.append(now)
        while child.exits[0] < now - self.restart_window_s:
            child.exits.popleft()
        return len(child.exits) > self.max_restarts

    def _finished_since_start(self) -> bool:
        """True when this cluster's learner wrote ``finished.json`` (an older one, from a
        run that is being continued, is kept until the new one replaces it)."""
        try:
            return (self.run_path / FINISHED_FILE).stat().st_mtime >= self.started - 1.0
        except FileNotFoundError:
            return False

    def _follow_scale(self, now: float) -> None:
        wanted = read_scale(self.run_path)
        if wanted is None or wanted == self.actors_target:
            return
        self.log(f"scaling actors {self.actors_target} -> {wanted}")
        self.actors_target = wanted
        actors = sorted(self.actors(), key=lambda c: c.ident)
        for child in actors[wanted:]:
            self.children.remove(child)
            child.terminate(now)
            if child.proc is not None:
                self.retiring.append(child)
        used = {c.ident for c in self.actors()} | {c.ident for c in self.retiring}
        ident = 0
        while len(self.actors()) < wanted:
            if ident not in used:
                self._launch("actor", ident, now)
            ident += 1
        self._dirty = True
