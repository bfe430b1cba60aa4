"""`gspl replay`, `gspl learner`, `gspl planner` and `gspl serve --roles ...`: service processes.

A process with the learner role first loads the run's secret (``runs/<name>/secret.key``
under ``--root``, or the file ``GSPL_RUN_SECRET_FILE`` names; see ``common.run_secret``) to
sign the weights it publishes, and exits with status 2 before any work when there is none.
Each process opens one Zenoh session for all its roles, serves one /metrics port, prints
one line on stderr when ready (``gspl <command> ready: role=... pid=... metrics=<url>
zenoh=<endpoint>``) and stops cleanly on SIGINT/SIGTERM: the learner checkpoints, every
service undeclares its keys, the session closes.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Annotated

import typer

from common.run_secret import RunKey, SecretError
from services.cli.config_cmd import (
    ConfigFileOption,
    OverridesOption,
    PresetOption,
    resolve_config,
)
from services.cli.signals import stop_on_signals

ROLES = ("replay", "learner", "planner")

RunOption = Annotated[str, typer.Option("--run", help="Run name: keys gspl/<name>/, runs/<name>/.")]
MetricsPortOption = Annotated[
    int | None,
    typer.Option("--metrics-port", help="First /metrics port tried (default cluster's)."),
]
RootOption = Annotated[Path, typer.Option("--root", help="Folder of runs.")]


def _log(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def load_run_key(run: str, root: Path) -> RunKey:
    """The run's signing key; a missing or unusable secret ends the command (status 2)."""
    from common.run_dir import RunDir

    try:
        RunDir.check_name(run)
        return RunKey.load(run, root)
    except (SecretError, ValueError) as e:
        _log(f"error: {e}")
        raise typer.Exit(2) from None


def parse_roles(text: str) -> list[str]:
    """Roles from "replay,learner[,planner]" in a fixed start order; raises ValueError."""
    names = [r.strip() for r in text.split(",") if r.strip()]
    unknown = [r for r in names if r not in ROLES]
    if unknown or not names:
        raise ValueError(f"--roles must be a comma list of {', '.join(ROLES)}, got {text!r}")
    return [r for r in ROLES if r in names]


def serve_roles(
    command: str,
    roles: list[str],
    run: str,
    preset: str,
    config_file: Path | None,
    overrides: list[str] | None,
    metrics_port: int | None,
    root: Path,
) -> None:
    """Run ``roles`` in this process until SIGINT/SIGTERM."""
    from common.thread_plan import apply_openmp_defaults

    apply_openmp_defaults()  # before torch loads: a service shares its cores by design
    cfg = resolve_config(
        preset, config_file, [f"run.name={run}", *(overrides or [])], distributed=True
    )
    key = load_run_key(cfg.run.name, root) if "learner" in roles else None
    stop = stop_on_signals()

    import torch
    import zenoh
    from prometheus_client import CollectorRegistry

    from common.bus import network_exposure, open_session
    from common.config import dump_toml
    from common.hardware import usable_cores
    from common.metrics import LearnerMetrics, PlannerMetrics, ReplayMetrics, start_metrics_server
    from common.model import torch_device
    from common.run_dir import RunDir
    from common.run_graph import run_graph
    from common.thread_plan import service_threads
    from services.learner.service import LearnerService
    from services.local.evaluation import RunEvaluator
    from services.planner.search import Planner
    from services.planner.service import PlannerService
    from services.replay.service import ReplayService

    try:
        threads = service_threads(usable_cores(), cfg.run.torch_threads, "learner" in roles)
    except ValueError as e:
        _log(f"error: {e}")
        raise typer.Exit(2) from None
    torch.set_num_threads(threads)
    registry = CollectorRegistry()
    graph = run_graph(cfg)
    run_dir = RunDir(cfg.run.name, root)
    if "replay" in roles or "learner" in roles:
        run_dir.config.write_text(dump_toml(cfg))
    replay: ReplayService | None = None
    learner: LearnerService | None = None
    try:
        if "replay" in roles:
            replay = ReplayService(cfg, run_dir, graph, ReplayMetrics(registry))
        if "learner" in roles:
            device = torch_device(cfg.run.device)
            evaluate = RunEvaluator(cfg, graph, run_dir, torch.device("cpu"))
            assert key is not None
            learner = LearnerService(
                cfg, run_dir, graph, LearnerMetrics(registry), device, evaluate, key=key
            )
    except (ValueError, OSError) as e:
        if replay is not None:
            replay.close()
        _log(f"error: {e}")
        raise typer.Exit(2) from None
    planner = (
        PlannerService(cfg.run.name, Planner(graph), PlannerMetrics(registry))
        if "planner" in roles
        else None
    )
    first_port = cfg.cluster.metrics_port if metrics_port is None else metrics_port
    endpoint = cfg.cluster.zenoh_router or cfg.cluster.zenoh_listen
    try:
        _, url = start_metrics_server(first_port, registry)
        session = open_session(cfg.cluster, set(roles))
    except (OSError, ValueError, zenoh.ZError) as e:
        for service in (replay, learner):
            if service is not None:
                service.close()
        _log(f"error: cannot start serving (metrics from port {first_port}, zenoh {endpoint}): {e}")
        raise typer.Exit(2) from None
    started = [s for s in (replay, planner, learner) if s is not None]
    try:
        for service in started:
            service.start(session)
        _log(
            f"gspl {command} ready: role={','.join(roles)} pid={os.getpid()} "
            f"metrics={url} zenoh={endpoint}"
        )
        if warning := network_exposure(cfg.cluster, set(roles)):
            _log(f"gspl {command}: warning: {warning}")
        if learner is not None and learner.run(stop):
            _log(f"gspl {command} finished: the run's summary is in {run_dir.finished}")
        elif learner is None:
            while not stop.wait(0.5):
                pass
    finally:
        for service in reversed(started):
            service.close()
        session.close()
    _log(f"gspl {command} stopped: role={','.join(roles)} pid={os.getpid()}")


def replay(
    run: RunOption = "local",
    preset: PresetOption = "paper",
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
    metrics_port: MetricsPortOption = None,
    root: RootOption = Path("runs"),
) -> None:
    """Run the replay service: confirmed inserts, sampling, rate limiting, persistence."""
    serve_roles("replay", ["replay"], run, preset, config_file, overrides, metrics_port, root)


def learner(
    run: RunOption = "local",
    preset: PresetOption = "paper",
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
    metrics_port: MetricsPortOption = None,
    root: RootOption = Path("runs"),
) -> None:
    """Run the learner: DDQN on sampled batches, versioned weights, checkpoints."""
    serve_roles("learner", ["learner"], run, preset, config_file, overrides, metrics_port, root)


def planner(
    run: RunOption = "local",
    preset: PresetOption = "paper",
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
    metrics_port: MetricsPortOption = None,
    root: RootOption = Path("runs"),
) -> None:
    """Run the planner service: JSON plan queries over the goal graph."""
    serve_roles("planner", ["planner"], run, preset, config_file, overrides, metrics_port, root)


def serve(
    roles: Annotated[
        str, typer.Option("--roles", help="Comma list of replay, learner, planner.")
    ] = "replay,learner",
    run: RunOption = "local",
    preset: PresetOption = "paper",
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
    metrics_port: MetricsPortOption = None,
    root: RootOption = Path("runs"),
) -> None:
    """Run several service roles in one process (one session, one /metrics port)."""
    try:
        names = parse_roles(roles)
    except ValueError as e:
        _log(f"error: {e}")
        raise typer.Exit(2) from None
    serve_roles("serve", names, run, preset, config_file, overrides, metrics_port, root)
