"""`gspl up`, `gspl down`, `gspl scale`: a whole distributed run on this machine; `gspl secret`:
the run's key pairs for services started one by one.

`gspl up` makes the run's key pairs (``runs/<name>/learner.key|pub`` and ``replay.key|pub``,
see ``common.run_secret``) before it starts any process, and passes ``--root`` to every
child, so every process loads the same ones."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Annotated, TextIO

import typer

from common.config import Config
from services.cli.choices import DEFAULT_PRESET
from services.cli.config_cmd import (
    ConfigFileOption,
    OverridesOption,
    PresetOption,
    RootOption,
    RunOption,
    check_tensorboard_installed,
    resolve_config,
)
from services.cli.run_claim import (
    OVERWRITE_HELP,
    RESUME_HELP,
    RunFolderError,
    clear,
    finished,
    resumes,
)

log = logging.getLogger(__name__)
DOWN_WAIT_S = 60.0
SCALE_WAIT_S = 10.0
GAVE_UP_EXIT = 3
"""`gspl up`'s exit status when it stopped the run because a process kept exiting."""


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def _is_gspl_process(pid: int) -> bool:
    """True if ``pid`` runs and is a gspl command (guards against a reused pid)."""
    if pid <= 0:
        return False
    try:
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False
    return b"gspl" in cmdline or b"services.cli.main" in cmdline


def _wait_gone(pids: list[int], timeout: float) -> list[int]:
    """Wait until none of ``pids`` runs; return those still running at the deadline."""
    deadline = time.monotonic() + timeout
    alive = [p for p in pids if _is_gspl_process(p)]
    while alive and time.monotonic() < deadline:
        time.sleep(0.2)
        alive = [p for p in alive if _is_gspl_process(p)]
    return alive


def _say(line: str, stream: TextIO) -> None:
    """Print a line, ignoring a terminal that has gone away (the cluster must still stop)."""
    with contextlib.suppress(OSError):
        print(line, file=stream, flush=True)


def _supervisor_stop_event() -> threading.Event:
    """Set by SIGINT, SIGTERM or SIGHUP (terminal closed); later signals only say that the
    cluster is stopping."""
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        if stop.is_set():
            log.info("stopping the cluster, please wait")
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, handler)
    return stop


def up(
    run: RunOption = "local",
    actors: Annotated[
        int | None, typer.Option("--actors", min=0, help="Actors (default cluster.actors).")
    ] = None,
    preset: PresetOption = DEFAULT_PRESET,
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
    steps: Annotated[
        int | None, typer.Option("--steps", min=1, help="Env-step budget (run.env_steps).")
    ] = None,
    seed: Annotated[int | None, typer.Option("--seed", min=0, help="Run seed.")] = None,
    init_from: Annotated[
        Path | None,
        typer.Option("--init-from", help="Start from this checkpoint's network (run.init_from)."),
    ] = None,
    no_tui: Annotated[
        bool, typer.Option("--no-tui", help="Print a one-line summary instead of the dashboard.")
    ] = False,
    tensorboard: Annotated[
        bool, typer.Option("--tensorboard", help="Also write TensorBoard events (run.tensorboard).")
    ] = False,
    resume: Annotated[bool, typer.Option("--resume", help=RESUME_HELP)] = False,
    overwrite: Annotated[bool, typer.Option("--overwrite", help=OVERWRITE_HELP)] = False,
    router: Annotated[
        bool,
        typer.Option(
            "--router",
            help="Also run a gspl router on cluster.zenoh_listen, with per-role credentials "
            "in the run folder; every process is its client.",
        ),
    ] = False,
    root: RootOption = Path("runs"),
) -> None:
    """Launch replay, learner and N actors; supervise them until the run ends.

    A run folder that holds a run is refused unless --resume or --overwrite is given.

    The run stops by itself after its final evaluation, at run.stop_at_success or at
    run.env_steps (or --steps), or earlier on Ctrl-C; crashed processes are restarted, but
    one that exits more than cluster.max_restarts times within cluster.restart_window_s
    stops the run (exit 3, with its last log lines). With --init-from a fresh run's learner
    starts from that checkpoint's network, widened to the run's goal graph. With --router
    the processes meet at a gspl router started first, with credentials and access control,
    instead of in Zenoh's peer mode."""
    from rich.console import Console

    from common.hardware import competing_load, other_work, usable_cores
    from common.run_dir import RunDir
    from common.run_secret import SecretError, ensure_secret
    from common.thread_plan import cluster_plan
    from services.cluster.cluster_file import read_cluster
    from services.cluster.local_router import LocalRouter
    from services.cluster.processes import LaunchSpec
    from services.cluster.supervisor import Supervisor
    from services.cluster.up import run_cluster

    sets = [f"run.name={run}", *(overrides or [])]
    if steps is not None:
        sets.append(f"run.env_steps={steps}")
    if seed is not None:
        sets.append(f"run.seed={seed}")
    if init_from is not None:
        sets.append(f"run.init_from={init_from.resolve()}")
    if tensorboard:
        sets.append("run.tensorboard=true")
    cfg = resolve_config(preset, config_file, sets)
    if router and cfg.cluster.zenoh_router:
        raise _fail("--router runs the run's own router; cluster.zenoh_router names another")
    check_tensorboard_installed(cfg)
    _check_weights_fit(cfg)
    count = cfg.cluster.actors if actors is None else actors
    sets.append(f"cluster.actors={max(count, 1)}")
    try:
        run_dir = RunDir(run, root, create=False)
    except ValueError as exc:
        raise _fail(str(exc)) from None
    try:
        current = read_cluster(run_dir.path)
    except (FileNotFoundError, ValueError):
        current = None
    if current is not None and _is_gspl_process(current.supervisor_pid):
        raise _fail(f"run {run!r} is already up (supervisor pid {current.supervisor_pid})")
    try:
        resumed = resumes(run_dir, resume, overwrite)
    except RunFolderError as exc:
        raise _fail(str(exc)) from None
    if resumed and (line := finished(run_dir, cfg)):
        typer.echo(line, err=True)
        return
    if cfg.run.init_from and not resumed:
        _check_init_from(cfg)
    if aside := clear(run_dir, overwrite):
        log.info("moved the old run folder aside to %s", aside)
    run_dir = RunDir(run, root)
    try:
        ensure_secret(run_dir.path)
    except SecretError as exc:
        raise _fail(str(exc)) from None
    spec = LaunchSpec(
        run=run,
        preset=preset,
        config_file=config_file.resolve() if config_file is not None else None,
        overrides=tuple(sets[1:]),
        root=root.resolve(),
        threads=cluster_plan(usable_cores(), count, cfg.run.torch_threads),
        router=LocalRouter(
            cfg.cluster.zenoh_listen, run_dir.path / "router", cfg.cluster.max_message_bytes
        )
        if router
        else None,
    )
    console = Console(stderr=True)

    def echo(line: str) -> None:
        _say(line, sys.stdout)

    def say(line: str, level: int = logging.INFO) -> None:
        if no_tui:
            log.log(level, "%s", line)
        else:
            with contextlib.suppress(OSError):
                console.log(f"warning: {line}" if level >= logging.WARNING else line)

    sup = Supervisor(
        spec,
        run_dir.path,
        count,
        first_port=cfg.cluster.metrics_port,
        zenoh=cfg.cluster.zenoh_router or cfg.cluster.zenoh_listen,
        log=say,
        max_restarts=cfg.cluster.max_restarts,
        restart_window_s=cfg.cluster.restart_window_s,
    )
    stop = _supervisor_stop_event()
    say(f"run {run!r}: {count} actors, preset {preset}, cluster file {run_dir.path}/cluster.json")
    assert spec.threads is not None
    say(f"threads: {spec.threads.describe()}")
    plan = spec.threads
    if warning := competing_load(plan.cores, planned=plan.busy(), load=other_work()):
        say(warning, logging.WARNING)
    run_cluster(sup, cfg.replay.capacity_episodes, stop, tui=not no_tui, console=console, echo=echo)
    if sup.finished:
        summary = json.loads(run_dir.finished.read_text(encoding="utf-8"))
        _say(json.dumps(summary), sys.stdout)
    say("stopped")
    if sup.gave_up is not None:
        _say(f"error: {sup.gave_up.describe()}", sys.stderr)
        raise typer.Exit(GAVE_UP_EXIT)


def _check_weights_fit(cfg: Config) -> None:
    """Refuse (exit 2), before any process is started, a run whose learner would refuse to
    start because its weights might not fit ``cluster.max_message_bytes``."""
    from services.learner.service import check_run_weights_fit

    try:
        check_run_weights_fit(cfg)
    except ValueError as exc:
        raise _fail(str(exc)) from None


def _check_init_from(cfg: Config) -> None:
    """Refuse (exit 2) a ``run.init_from`` checkpoint the learner could not start from,
    before any process is started."""
    from common.network import build_network
    from common.run_graph import run_graph
    from services.learner.transfer import init_from_checkpoint

    graph = run_graph(cfg)
    try:
        init_from_checkpoint(build_network(graph, cfg), cfg.run.init_from, cfg, graph)
    except (ValueError, FileNotFoundError) as exc:
        raise _fail(str(exc)) from None


def down(
    run: RunOption = "local",
    root: RootOption = Path("runs"),
) -> None:
    """Stop a cluster started by `gspl up`: its supervisor stops every process in order."""
    from services.cluster.cluster_file import read_cluster, remove_cluster

    path = root / run
    try:
        state = read_cluster(path)
    except (FileNotFoundError, ValueError) as exc:
        raise _fail(str(exc)) from None
    if _is_gspl_process(state.supervisor_pid):
        os.kill(state.supervisor_pid, signal.SIGTERM)
        if not _wait_gone([state.supervisor_pid], DOWN_WAIT_S):
            typer.echo(f"stopped run {run!r} (supervisor pid {state.supervisor_pid})")
            return
        typer.echo(f"supervisor {state.supervisor_pid} did not stop; stopping its processes")
    pids = [p.pid for p in state.processes if _is_gspl_process(p.pid)]
    for pid in pids:
        os.kill(pid, signal.SIGTERM)
    for pid in _wait_gone(pids, DOWN_WAIT_S / 2):
        os.kill(pid, signal.SIGKILL)
    remove_cluster(path)
    typer.echo(f"stopped run {run!r} ({len(pids)} processes without a supervisor)")


def scale(
    run: RunOption = "local",
    actors: Annotated[int, typer.Option("--actors", min=0, help="Wanted actor count.")] = 2,
    root: RootOption = Path("runs"),
) -> None:
    """Change the number of actors of a running cluster."""
    from services.cluster.cluster_file import read_cluster, write_scale

    path = root / run
    try:
        state = read_cluster(path)
    except (FileNotFoundError, ValueError) as exc:
        raise _fail(str(exc)) from None
    if not _is_gspl_process(state.supervisor_pid):
        raise _fail(f"the supervisor of run {run!r} (pid {state.supervisor_pid}) is not running")
    write_scale(path, actors)
    deadline = time.monotonic() + SCALE_WAIT_S
    while time.monotonic() < deadline:
        if read_cluster(path).actors_target == actors:
            typer.echo(f"run {run!r}: scaling to {actors} actors")
            return
        time.sleep(0.2)
    raise _fail(f"the supervisor did not take the request within {SCALE_WAIT_S:.0f} s")


def secret(
    run: RunOption = "local",
    root: RootOption = Path("runs"),
) -> None:
    """Make the run's key pairs (runs/<name>/<role>.key, mode 0600, and <role>.pub for the
    learner and replay) if absent; print their paths.

    `gspl learner`, `gspl replay`, `gspl serve` and `gspl actor` need them; `gspl up` makes
    them itself."""
    from common.run_dir import RunDir
    from common.run_secret import SecretError, create_secret

    try:
        paths = create_secret(RunDir(run, root).path)
    except (SecretError, ValueError, OSError) as exc:
        raise _fail(str(exc)) from None
    typer.echo("\n".join(map(str, paths)))
