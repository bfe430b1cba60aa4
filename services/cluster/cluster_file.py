"""The files a running cluster shares with other commands, in ``runs/<name>/``.

- ``cluster.json`` (written by the supervisor on every change, atomically): the
  supervisor's pid, the Zenoh endpoint, the wanted actor count and one record per
  process (role, id, pid, metrics URL, Zenoh endpoint, restarts, state, log file).
  ``gspl down`` and the tests read it.
- ``scale.json`` (written by ``gspl scale``): ``{"actors": N}``; the supervisor watches
  it and starts or stops actors until N run.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

CLUSTER_FILE = "cluster.json"
SCALE_FILE = "scale.json"


@dataclass
class ProcessRecord:
    """One supervised process as ``cluster.json`` lists it."""

    role: str
    id: int
    pid: int
    metrics_url: str
    zenoh: str
    restarts: int
    state: str  # starting | running | backoff | stopping | exited
    log: str


@dataclass
class ClusterState:
    """What ``cluster.json`` holds."""

    run: str
    supervisor_pid: int
    zenoh: str
    actors_target: int
    started: float
    updated: float
    processes: list[ProcessRecord] = field(default_factory=list)


def _write_atomic(path: Path, doc: dict[str, Any]) -> None:
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def write_cluster(run_path: Path, state: ClusterState) -> None:
    """Replace ``cluster.json`` in ``run_path`` with ``state``."""
    _write_atomic(run_path / CLUSTER_FILE, asdict(state))


def read_cluster(run_path: Path) -> ClusterState:
    """The cluster state of a run; raises FileNotFoundError or ValueError naming the problem."""
    path = run_path / CLUSTER_FILE
    if not path.exists():
        raise FileNotFoundError(f"no running cluster: {path} does not exist")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        records = [ProcessRecord(**p) for p in doc.pop("processes")]
        return ClusterState(**doc, processes=records)
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise ValueError(f"{path} is not a valid cluster file: {exc}") from None


def remove_cluster(run_path: Path) -> None:
    """Delete ``cluster.json`` and ``scale.json`` (the cluster has stopped)."""
    for name in (CLUSTER_FILE, SCALE_FILE):
        (run_path / name).unlink(missing_ok=True)


def write_scale(run_path: Path, actors: int) -> None:
    """Ask the supervisor of the run for ``actors`` actors."""
    if actors < 0:
        raise ValueError(f"actor count must be >= 0, got {actors}")
    _write_atomic(run_path / SCALE_FILE, {"actors": actors})


def read_scale(run_path: Path) -> int | None:
    """The requested actor count, or None when there is no valid request."""
    try:
        doc = json.loads((run_path / SCALE_FILE).read_text(encoding="utf-8"))
    except (FileNotFoundError, json.JSONDecodeError):
        return None
    actors = doc.get("actors") if isinstance(doc, dict) else None
    if isinstance(actors, bool) or not isinstance(actors, int) or actors < 0:
        return None
    return actors
