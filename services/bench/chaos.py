"""``gspl bench chaos``: a whole run under repeated SIGKILLs, then what survived it.

The cluster: replay, the learner and ``ACTORS`` actors under the ``gspl up`` supervisor,
in this process (as ``gspl bench cluster``), on loopback, in peer mode or (topology
``router``) as clients of a ``gspl router`` with credentials that the supervisor runs
too; ``cluster.ack_log`` on, periodic evaluations off and ``run.stop_at_success`` 0 (the
run ends at its budget, which is sized to end well within the soak's minutes).
Once every process has printed its ready line, a seeded driver SIGKILLs one process
group every ``kill_every`` seconds (drawn uniformly) of a healthy cluster: each interval
starts once every process serves again after the last kill. The role comes from a
shuffled round of replay, learner and actor (so every role is hit once in each three
kills), the actor at random; in the router topology the first round also holds the
router, which is killed that once. The supervisor restarts what died; a kill's recovery
time runs from the kill to the restarted process's ready line, and for the router on to
when every other process's session has connected to it again (its
``gspl_router_clients``). The soak ends when the learner finished the run (exit 0 with
``finished.json``), when the supervisor gives up on a process, or at the time limit; the
last two fail.

Checks, on the run folder afterwards:

- ``every_role_killed``: replay, the learner and an actor (and the router) were each killed
  at least once;
- ``clients_reconnected`` (router topology): after the router's kill, every client
  connected to the restarted router;
- ``acked_stored``: every digest an actor logged as acknowledged is the digest of an
  episode in replay's segment files (read back with ``segments.read_segments``);
- ``no_duplicates``: no digest occurs twice in the segments;
- ``learner_restores_monotonic``: the ``learner_resume`` events of metrics.jsonl never
  restore fewer updates, or an older weights version, than the restore before;
- ``finished``: ``finished.json`` was written with the budget's env steps;
- ``update_ratio``: its ``updates_per_env_step`` is within ``RATIO_TOLERANCE`` of the
  configured one.

Besides, for each learner kill, the updates it had made less those its next restore
brought back (``learner_updates_lost``: replay counted their samples, so they are missing
from the ratio). Replay keeps every episode on disk (its capacity is raised to the budget
where lower), so no acknowledged episode is pruned before it is checked.
"""

from __future__ import annotations

import json
import os
import random
import signal
import statistics
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import Config
from common.episode_digest import episode_digest
from common.metrics import scrape
from common.run_dir import RunDir
from services.actor.ack_log import read_acks
from services.cluster.local_router import LocalRouter
from services.cluster.processes import Child, LaunchSpec, free_loopback_endpoint, next_free_port
from services.cluster.supervisor import Supervisor
from services.replay.segments import ReadStats, read_segments

ACTORS = 4
ROLES = ("replay", "learner", "actor")
TOPOLOGIES = ("peer", "router")
RUN = "chaos"
KILL_EVERY_S = (30.0, 90.0)
FULL_KILL_RATE_MINUTES = 10.0
"""Soaks shorter than this scale the default kill interval down in proportion."""
STARTUP_S = 45.0
"""Allowed for the cluster to start and for the final evaluation (2 loaded cores)."""
BUDGET_SHARE = 0.7
"""Share of the time left after start-up the budget is sized to take."""
STEPS_PER_S = {"smoke": 14.0, "cpu": 4.0}
"""Env steps/s of a 4-actor cluster under kills on 2 shared CPU cores: smoke measured
(16), cpu a guess from its 4x costlier updates."""
RATIO_TOLERANCE = 0.10
TICK_S = 0.2


def default_kill_every(minutes: float) -> tuple[float, float]:
    """30-90 s, scaled down for soaks shorter than ``FULL_KILL_RATE_MINUTES``."""
    scale = min(1.0, minutes / FULL_KILL_RATE_MINUTES)
    return KILL_EVERY_S[0] * scale, KILL_EVERY_S[1] * scale


def parse_kill_every(text: str) -> tuple[float, float]:
    """``LO-HI`` seconds as a pair; ValueError naming a bad range."""
    lo, _, hi = text.partition("-")
    try:
        low, high = float(lo), float(hi)
    except ValueError:
        low = high = -1.0
    if not 0 < low <= high:
        raise ValueError(f"--kill-every: expected seconds LO-HI such as 30-90, got {text!r}")
    return low, high


def check_preset(preset: str) -> str:
    """``preset`` if the soak runs on it; else ValueError."""
    if preset not in STEPS_PER_S:
        raise ValueError(f"--preset: the soak runs {' or '.join(STEPS_PER_S)}, got {preset!r}")
    return preset


def sized_budget(preset: str, minutes: float) -> int:
    """An env-step budget a soak of ``minutes`` on ``preset`` reaches in time."""
    running_s = minutes * 60.0 - STARTUP_S
    if running_s <= 0:
        raise ValueError(f"--minutes: a soak needs more than {STARTUP_S / 60:g} minutes")
    return max(1, int(STEPS_PER_S[check_preset(preset)] * running_s * BUDGET_SHARE))


def soak_overrides(cfg: Config, budget: int, seed: int) -> list[str]:
    """The ``--set`` flags that make ``cfg``'s run a soak: budget, ack logs, loopback."""
    return [
        f"run.name={RUN}",
        f"run.seed={seed}",
        f"run.env_steps={budget}",
        "run.stop_at_success=0",
        "eval.every_env_steps=0",
        f"cluster.actors={ACTORS}",
        "cluster.ack_log=true",
        f"cluster.zenoh_listen={free_loopback_endpoint()}",
        f"replay.capacity_episodes={max(cfg.replay.capacity_episodes, budget)}",
    ]


def soak_spec(cfg: Config, preset: str, sets: list[str], root: Path, topology: str) -> LaunchSpec:
    """The launch spec of a soak in the runs folder ``root``: ``cfg``'s flags and, in the
    router topology, a router on ``cfg``'s listen endpoint with the run's credentials."""
    router = None
    if check_topology(topology) == "router":
        folder = RunDir(RUN, root, create=False).path / "router"
        router = LocalRouter(cfg.cluster.zenoh_listen, folder, cfg.cluster.max_message_bytes)
    return LaunchSpec(RUN, preset, None, tuple(sets), root, router=router)


@dataclass
class Kill:
    """One SIGKILL and, once the process serves again, how long that took."""

    process: str
    pid: int
    at: float
    wall_time: float
    updates: int | None = None  # the learner's update count just before it was killed
    recovered_s: float | None = None


def check_topology(topology: str) -> str:
    """``topology`` if the soak runs it; else ValueError."""
    if topology not in TOPOLOGIES:
        raise ValueError(f"--topology: expected {' or '.join(TOPOLOGIES)}, got {topology!r}")
    return topology


class ChaosDriver:
    """Kills a seeded random process of ``sup`` every ``kill_every`` seconds of a cluster
    whose every process serves: each interval starts once the last kill has recovered.
    With ``router``, the first round of kills also holds the router's one kill."""

    def __init__(
        self, sup: Supervisor, kill_every: tuple[float, float], seed: int, router: bool = False
    ) -> None:
        self.sup, self.kill_every = sup, kill_every
        self.began = time.monotonic()
        self.rng = random.Random(seed)
        self.kills: list[Kill] = []
        self.next_at: float | None = None
        self._round: list[str] = []
        self.roles = (*ROLES, "router") if router else ROLES
        """The roles this driver kills."""
        self._router_kill_due = router
        self._target: str | None = None

    def tick(self, now: float) -> None:
        """Note recoveries; once everything serves, schedule kills and make the due one."""
        for kill in self.kills:
            child = self._child(kill.process)
            if kill.recovered_s is None and child is not None and self._recovered(child, kill.pid):
                kill.recovered_s = now - kill.at
        if self.next_at is None:
            if all(self._recovered(c) for c in self.sup.children):
                self.next_at = now + self.rng.uniform(*self.kill_every)
            return
        if now < self.next_at:
            return
        if self._target is None:
            self._target = self._draw()
        child = self._child(self._target)
        if child is None or not _serving(child):
            return  # still restarting from an earlier kill: wait for it
        pid = child.pid
        updates = _learner_updates(child) if child.role == "learner" else None
        os.killpg(pid, signal.SIGKILL)
        self.kills.append(Kill(child.name, pid, now, time.time(), updates))
        self.sup.log(f"chaos: SIGKILL {child.name} (pid {pid})")
        self._target = None
        self.next_at = None  # the next interval starts once every process serves again

    def _draw(self) -> str:
        if not self._round:
            self._round = list(ROLES) + (["router"] if self._router_kill_due else [])
            self._router_kill_due = False
            self.rng.shuffle(self._round)
        role = self._round.pop()
        ident = self.rng.randrange(ACTORS) if role == "actor" else 0
        return f"{role}-{ident}"

    def _recovered(self, child: Child, killed_pid: int = 0) -> bool:
        """``child`` serves again; a router also has every other process's session back."""
        if not _serving(child, killed_pid):
            return False
        return child.role != "router" or _router_clients(child) >= len(self.sup.children) - 1

    def _child(self, name: str) -> Child | None:
        return next((c for c in self.sup.children if c.name == name), None)


def _learner_updates(child: Child) -> int | None:
    """The learner's update count from its metrics page (None when it does not answer)."""
    try:
        return int(scrape(child.metrics_url, timeout=1.0)["gspl_learner_updates_total"])
    except (OSError, KeyError, ValueError):
        return None


def _router_clients(child: Child) -> int:
    """The client sessions the router counts (0 when it does not answer)."""
    try:
        return int(scrape(child.metrics_url, timeout=1.0)["gspl_router_clients"])
    except (OSError, KeyError, ValueError):
        return 0


def _serving(child: Child, killed_pid: int = 0) -> bool:
    """True when ``child`` runs a process other than ``killed_pid`` that printed its ready
    line."""
    return child.state() == "running" and child.pid not in (0, killed_pid)


def run_soak(
    sup: Supervisor, driver: ChaosDriver, limit_s: float, log: Callable[[str], None]
) -> tuple[float, int]:
    """Supervise and kill until the run finished, the supervisor gave up or ``limit_s``
    passed; stop every process; the seconds it ran and the restarts it saw."""
    sup.start()
    try:
        while not sup.finished and sup.gave_up is None:
            now = time.monotonic()
            if now - driver.began > limit_s:
                log(f"chaos: time limit of {limit_s:.0f} s reached")
                break
            sup.tick()
            driver.tick(now)
            time.sleep(TICK_S)
        restarts = sup.restarts
    finally:
        sup.stop()
    return time.monotonic() - driver.began, restarts


def stored_digests(run: RunDir, max_bytes: int) -> tuple[list[bytes], ReadStats]:
    """The digest of every episode in the run's replay segments, oldest first."""
    stats = ReadStats()
    return [episode_digest(m) for m in read_segments(run.replay, max_bytes, stats)], stats


def restores(run: RunDir) -> list[dict[str, float]]:
    """The learner's restores in order: when, the update count and the weights version."""
    return [
        {"time": r["time"], "updates": r["updates"], "weights_version": r["weights_version"]}
        for r in run.read_metrics()
        if r.get("event") == "learner_resume"
    ]


def updates_lost(kills: list[Kill], restored: list[dict[str, float]]) -> int | None:
    """Updates the learner made but did not restore: at each kill, its count less what the
    next restore brought back (all of it when it started afresh); None when a count is
    unknown."""
    total = 0
    for kill in (k for k in kills if k.process.startswith("learner")):
        if kill.updates is None:
            return None
        later = [r["updates"] for r in restored if r["time"] >= kill.wall_time]
        total += kill.updates - int(later[0] if later else 0)
    return total


def _monotonic(rows: list[dict[str, float]]) -> bool:
    return all(
        later[key] >= earlier[key]
        for earlier, later in zip(rows, rows[1:], strict=False)
        for key in ("updates", "weights_version")
    )


def _quantiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "max": None}
    return {"p50": round(statistics.median(values), 2), "max": round(max(values), 2)}


def verdict(
    cfg: Config, run: RunDir, driver: ChaosDriver, sup: Supervisor, soak: tuple[float, int]
) -> dict[str, Any]:
    """The soak's figures and checks, as one JSON-ready dict."""
    acked = read_acks(run.path)
    stored, stats = stored_digests(run, cfg.cluster.max_message_bytes)
    stored_set = {d.hex() for d in stored}
    missing = set(acked) - stored_set
    restored = restores(run)
    summary = json.loads(run.finished.read_text(encoding="utf-8")) if run.finished.exists() else {}
    ratio = summary.get("updates_per_env_step")
    configured = cfg.replay.samples_per_insert / cfg.learner.batch_size
    recoveries = [k.recovered_s for k in driver.kills if k.recovered_s is not None]
    kills = Counter(k.process.partition("-")[0] for k in driver.kills)
    roles = driver.roles
    router_kills = [k for k in driver.kills if k.process.startswith("router")]
    checks = {
        "every_role_killed": all(kills[role] for role in roles),
        "acked_stored": bool(acked) and not missing,
        "no_duplicates": len(stored) == len(stored_set),
        "learner_restores_monotonic": _monotonic(restored),
        "finished": summary.get("env_steps", 0) >= cfg.run.env_steps,
        "update_ratio": ratio is not None and abs(ratio / configured - 1) <= RATIO_TOLERANCE,
    }
    if "router" in roles:
        checks["clients_reconnected"] = all(k.recovered_s is not None for k in router_kills)
    return {
        "preset": sup.spec.preset,
        "topology": "router" if sup.spec.router is not None else "peer",
        "seed": cfg.run.seed,
        "actors": ACTORS,
        "env_steps_budget": cfg.run.env_steps,
        "env_steps": summary.get("env_steps"),
        "elapsed_s": round(soak[0], 1),
        "kill_every_s": list(driver.kill_every),
        "kills": {role: kills[role] for role in roles},
        "kill_log": [
            {
                "at_s": round(k.at - driver.began, 1),
                "process": k.process,
                "recovery_s": None if k.recovered_s is None else round(k.recovered_s, 2),
            }
            for k in driver.kills
        ],
        "recovery_s": {
            **_quantiles(recoveries),
            "unrecovered": len(driver.kills) - len(recoveries),
        },
        "restarts": soak[1],
        "gave_up": None if sup.gave_up is None else sup.gave_up.name,
        "episodes_acknowledged": len(set(acked)),
        "ack_lines": len(acked),
        "episodes_stored": len(stored),
        "acknowledged_not_stored": len(missing),
        "duplicates": len(stored) - len(stored_set),
        "segment_torn_tails": int(stats.torn_tail),
        "segment_corrupt_records": stats.corrupt,
        "learner_restores": [{k: r[k] for k in ("updates", "weights_version")} for r in restored],
        "learner_updates_lost": updates_lost(driver.kills, restored),
        "updates_per_env_step": ratio,
        "configured_updates_per_env_step": round(configured, 4),
        "checks": checks,
        "passed": all(checks.values()),
        "cpus": os.cpu_count(),
    }


def run_chaos_bench(
    cfg: Config,
    spec: LaunchSpec,
    root: Path,
    minutes: float,
    kill_every: tuple[float, float],
    log: Callable[[str], None],
) -> dict[str, Any]:
    """A soak of at most ``minutes`` in the runs folder ``root`` (``spec``'s), checked."""
    run = RunDir(RUN, root)
    if run.held() is not None:
        raise ValueError(f"{run.path} holds a run; the soak needs an empty folder")
    first_port = next_free_port(cfg.cluster.metrics_port, set())
    sup = Supervisor(
        spec,
        run.path,
        ACTORS,
        first_port,
        cfg.cluster.zenoh_listen,
        run.path,
        log=log,
        max_restarts=cfg.cluster.max_restarts,
        restart_window_s=cfg.cluster.restart_window_s,
    )
    driver = ChaosDriver(sup, kill_every, cfg.run.seed, router=spec.router is not None)
    through = " through a router" if spec.router else ""
    log(
        f"chaos: {ACTORS} actors{through}, budget {cfg.run.env_steps} env steps, a kill every "
        f"{kill_every[0]:g}-{kill_every[1]:g} s, at most {minutes:g} min"
    )
    return verdict(cfg, run, driver, sup, run_soak(sup, driver, minutes * 60.0, log))
