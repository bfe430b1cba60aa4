"""Running a grid cell by cell, each cell the run of its name under ``<root>/<experiment>/``.

A cell is done when its run folder holds ``finished.json`` for at least its budget, or one
that stopped at its ``run.stop_at_success`` (``RunDir.done``, the rule of ``gspl train
--resume`` and ``gspl up --resume``); it is then skipped. Any other cell is started as its
runner starts a run of that name, and both runners resume what the folder holds (an
experiment resumes its own cells by design, so it takes no ``--resume`` or
``--overwrite``): ``LocalTrainer(resume=True)`` (``gspl train --resume``) from
``checkpoints/latest.pt`` and the replay segments, the cluster's learner from the same
checkpoint and its replay from its segments (``gspl up --resume``). Before any
work, ``plan`` refuses a folder that cannot be resumed: one made with other settings (only
``RESUMABLE_CHANGES`` may differ), one holding a run (a checkpoint or ``finished.json``)
but no ``config.toml`` (not a run the grid started), one whose cluster is up, and, in
process, one with replay data but no checkpoint (a run killed before its first checkpoint).
"""

from __future__ import annotations

import json
import os
import threading
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import ConfigError, config_to_dict, load_config
from common.run_dir import RunDir
from services.cluster.cluster_file import read_cluster
from services.experiment.grid import Cell, Experiment, ExperimentError
from services.experiment.progress import GridProgress, MetricsTail

RESUMABLE_CHANGES = frozenset(
    {
        "run.env_steps",
        "policy.eps_anneal_steps",
        "run.device",
        "run.torch_threads",
        "cluster.actors",
        "run.keep_checkpoints",
    }
)
"""Settings a run may resume with changed: its budget (and the anneal it sets), where it
runs and how many checkpoints it keeps."""


class Stopped(Exception):
    """The grid was stopped (Ctrl-C or SIGTERM) during a cell; running it again resumes."""

    def __init__(self, cell: str) -> None:
        super().__init__(f"stopped during cell {cell!r}")
        self.cell = cell


@dataclass(frozen=True)
class CellState:
    """Where a cell stands before the grid runs."""

    status: str  # done | resume | new
    env_steps: int  # env steps made so far


@dataclass(frozen=True)
class Outcome:
    """What the grid did with a cell, and the run's summary (``finished.json``)."""

    cell: str
    status: str  # skipped | ran | resumed
    summary: dict[str, Any]


def experiment_root(root: Path, experiment: Experiment) -> Path:
    """The folder of the experiment's runs: ``<root>/<name>``."""
    return root / experiment.name


def read_finished(path: Path) -> dict[str, Any] | None:
    """A run folder's ``finished.json``, or None when there is none."""
    try:
        return json.loads((path / "finished.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        return None
    except ValueError as exc:
        raise ExperimentError(f"{path / 'finished.json'}: unreadable: {exc}") from None


def plan(experiment: Experiment, root: Path) -> dict[str, CellState]:
    """Every cell's state, by name; raises ExperimentError for a folder that cannot be
    resumed (see the module docstring)."""
    states = {}
    for cell in experiment.cells:
        path = experiment_root(root, experiment) / cell.name
        states[cell.name] = _state(cell, path, experiment.runner)
    return states


def _state(cell: Cell, path: Path, runner: str) -> CellState:
    run = RunDir(cell.name, path.parent, create=False)
    if not run.config.exists():
        if (held := run.held()) is not None:
            raise ExperimentError(
                f"cell {cell.name!r}: {path} holds a run ({held.relative_to(path)}) but no "
                "config.toml, so not one this grid started; move it away to run the cell"
            )
        return CellState("new", 0)
    _check_same_config(cell, run.config)  # a finished cell too: its result must fit
    finished = read_finished(path)
    if finished is not None and run.done(cell.env_steps, cell.cfg.run.stop_at_success):
        return CellState("done", int(finished["env_steps"]))
    if runner == "cluster":
        pid = _cluster_up(path)
        if pid is not None:
            raise ExperimentError(f"cell {cell.name!r}: its cluster is up (supervisor pid {pid})")
    elif not (path / "checkpoints" / "latest.pt").exists() and _has_files(path / "replay"):
        raise ExperimentError(
            f"cell {cell.name!r}: {path} holds replay data but no checkpoints/latest.pt "
            "(the run stopped before its first checkpoint); remove the folder to start it again"
        )
    record = MetricsTail(path / "metrics.jsonl").read()
    return CellState("resume", int(record["env_steps"]) if record else 0)


def _check_same_config(cell: Cell, saved: Path) -> None:
    try:
        old = config_to_dict(load_config(None, saved))
    except ConfigError as exc:
        raise ExperimentError(f"cell {cell.name!r}: cannot read {saved}: {exc}") from None
    new = config_to_dict(cell.cfg)
    changed = [
        f"{section}.{key} {old[section][key]!r} -> {value!r}"
        for section, values in new.items()
        for key, value in values.items()
        if value != old[section][key] and f"{section}.{key}" not in RESUMABLE_CHANGES
    ]
    if changed:
        raise ExperimentError(
            f"cell {cell.name!r}: {saved.parent} was started with other settings "
            f"({', '.join(changed)}); restore them or remove the folder"
        )


def _has_files(folder: Path) -> bool:
    return folder.is_dir() and any(p.is_file() and p.stat().st_size for p in folder.iterdir())


def _cluster_up(path: Path) -> int | None:
    """The pid of the gspl supervisor of the cluster in ``path``, if one runs."""
    try:
        pid = read_cluster(path).supervisor_pid
    except (FileNotFoundError, ValueError):
        return None
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return None
    return pid if pid != os.getpid() and b"gspl" in cmdline else None


def run_grid(
    experiment: Experiment,
    root: Path,
    states: dict[str, CellState],
    progress: GridProgress,
    stop: threading.Event,
) -> list[Outcome]:
    """Run every cell that is not done, one after another; raises Stopped when ``stop`` is
    set or Ctrl-C comes during a cell (its run keeps what it made)."""
    folder = experiment_root(root, experiment)
    outcomes = []
    for cell in experiment.cells:
        state = states[cell.name]
        if state.status == "done":
            progress.skip(cell.name, cell.env_steps)
            summary = read_finished(folder / cell.name)
            outcomes.append(Outcome(cell.name, "skipped", summary or {}))
            continue
        if stop.is_set():
            raise Stopped(cell.name)
        progress.start(cell.name, cell.env_steps, state.env_steps)
        if experiment.runner == "local":
            summary = _run_local(cell, folder, progress)
        else:
            summary = _run_cluster(cell, experiment.preset, folder, progress, stop)
        progress.finish(cell.env_steps, summary)
        status = "resumed" if state.status == "resume" else "ran"
        outcomes.append(Outcome(cell.name, status, summary))
    return outcomes


def _run_local(cell: Cell, folder: Path, progress: GridProgress) -> dict[str, Any]:
    """The cell in this process, as ``gspl train`` (``--resume`` when it has a checkpoint)."""
    from services.local.trainer import LocalTrainer  # torch: loaded only to run a cell

    run_dir = RunDir(cell.name, folder)
    try:
        trainer = LocalTrainer(cell.cfg, run_dir, resume=run_dir.latest_checkpoint.exists())
    except (ValueError, FileNotFoundError) as exc:
        raise ExperimentError(f"cell {cell.name!r}: {exc}") from None
    try:
        return trainer.train(progress.update)
    except KeyboardInterrupt:
        raise Stopped(cell.name) from None
    finally:
        trainer.close()  # checkpoints, so an interrupted cell resumes where it stopped


def _run_cluster(
    cell: Cell, preset: str, folder: Path, progress: GridProgress, stop: threading.Event
) -> dict[str, Any]:
    """The cell as ``gspl up --run <cell> --root <folder>`` would run it, until finished."""
    from rich.console import Console  # these, and torch, are loaded only to run a cell

    from common.hardware import usable_cores
    from common.thread_plan import cluster_plan
    from services.cluster.processes import LaunchSpec
    from services.cluster.supervisor import Supervisor
    from services.cluster.up import run_cluster
    from services.learner.service import check_run_weights_fit

    cfg = cell.cfg
    try:
        check_run_weights_fit(cfg)
    except ValueError as exc:
        raise ExperimentError(f"cell {cell.name!r}: {exc}") from None
    run_dir = RunDir(cell.name, folder)
    threads = cluster_plan(usable_cores(), cfg.cluster.actors, cfg.run.torch_threads)
    spec = LaunchSpec(
        run=cell.name,
        preset=preset,
        overrides=cell.overrides,
        root=folder.resolve(),
        threads=threads,
    )
    sup = Supervisor(
        spec,
        run_dir.path,
        cfg.cluster.actors,
        first_port=cfg.cluster.metrics_port,
        zenoh=cfg.cluster.zenoh_router or cfg.cluster.zenoh_listen,
        log=progress.log,
    )
    tail = MetricsTail(run_dir.metrics)

    def tick(_summary_line: str) -> None:
        record = tail.read()
        if record is not None:
            progress.update(record)

    run_cluster(
        sup, cfg.replay.capacity_episodes, stop, tui=False, console=Console(stderr=True), echo=tick
    )
    summary = read_finished(run_dir.path)
    if not sup.finished or summary is None:
        raise Stopped(cell.name)
    return summary
