"""`gspl replay`, `gspl learner`, `gspl planner` and `gspl serve --roles ...`: service processes.

A process with the learner or the replay role first loads the run's keys (see
``common.run_secret``): its roles' private keys (``runs/<name>/<role>.key`` under
``--root``, or the file ``GSPL_<ROLE>_KEY_FILE`` names), to sign the learner's weights and
replay's replies, and the other roles' public keys; it exits with status 2 before any work
when one is missing.
The roles run in ``services.cluster.serve`` until SIGINT/SIGTERM.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

from common.run_secret import KEY_ROLES, RunKeys, SecretError
from services.cli.choices import DEFAULT_PRESET
from services.cli.config_cmd import (
    ConfigFileOption,
    OverridesOption,
    PresetOption,
    RootOption,
    RunOption,
    resolve_config,
)
from services.cli.signals import stop_on_signals

log = logging.getLogger(__name__)

MetricsPortOption = Annotated[
    int | None,
    typer.Option("--metrics-port", help="First /metrics port tried (default cluster's)."),
]


def load_run_keys(run: str, root: Path, roles: list[str]) -> RunKeys:
    """The run's keys, the private keys of ``roles`` among them; a missing or unusable key
    ends the command (status 2)."""
    from common.run_dir import RunDir

    try:
        RunDir.check_name(run)
        return RunKeys.load(run, root, [r for r in roles if r in KEY_ROLES])
    except (SecretError, ValueError) as e:
        log.error("%s", e)
        raise typer.Exit(2) from None


def serve_command(
    command: str,
    roles: list[str],
    run: str,
    preset: str,
    config_file: Path | None,
    overrides: list[str] | None,
    metrics_port: int | None,
    root: Path,
) -> None:
    """Resolve the config and the key, then run ``roles`` until SIGINT/SIGTERM."""
    from common.thread_plan import apply_openmp_defaults

    apply_openmp_defaults()  # before torch loads: a service shares its cores by design
    cfg = resolve_config(preset, config_file, [f"run.name={run}", *(overrides or [])])
    signs = any(r in KEY_ROLES for r in roles)
    key = load_run_keys(cfg.run.name, root, roles) if signs else None
    from services.cluster.serve import ServeError, serve_roles

    try:
        serve_roles(command, roles, cfg, key, metrics_port, root, stop_on_signals())
    except ServeError as e:
        log.error("%s", e)
        raise typer.Exit(2) from None


def _role_command(role: str, summary: str) -> Callable[..., None]:
    """The command ``gspl <role>``: that one role in a process of its own."""

    def command(
        run: RunOption = "local",
        preset: PresetOption = DEFAULT_PRESET,
        config_file: ConfigFileOption = None,
        overrides: OverridesOption = None,
        metrics_port: MetricsPortOption = None,
        root: RootOption = Path("runs"),
    ) -> None:
        serve_command(role, [role], run, preset, config_file, overrides, metrics_port, root)

    command.__doc__ = summary
    return command


replay = _role_command(
    "replay", "Run the replay service: confirmed inserts, sampling, rate limiting, persistence."
)
learner = _role_command(
    "learner", "Run the learner: DDQN on sampled batches, versioned weights, checkpoints."
)
planner = _role_command(
    "planner", "Run the planner service: JSON plan queries over the goal graph."
)


def serve(
    roles: Annotated[
        str, typer.Option("--roles", help="Comma list of replay, learner, planner.")
    ] = "replay,learner",
    run: RunOption = "local",
    preset: PresetOption = DEFAULT_PRESET,
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
    metrics_port: MetricsPortOption = None,
    root: RootOption = Path("runs"),
) -> None:
    """Run several service roles in one process (one session, one /metrics port)."""
    from services.cluster.serve import parse_roles

    try:
        names = parse_roles(roles)
    except ValueError as e:
        log.error("%s", e)
        raise typer.Exit(2) from None
    serve_command("serve", names, run, preset, config_file, overrides, metrics_port, root)
