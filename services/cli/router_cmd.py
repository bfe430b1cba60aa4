"""`gspl router`: the run's Zenoh router (TLS, credentials and access control when given)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated

import typer

from common.config import ClusterConfig
from common.logs import announce
from services.cli.config_cmd import RunOption
from services.cli.signals import stop_on_signals

log = logging.getLogger(__name__)


def router(
    run: RunOption = "local",
    listen: Annotated[
        list[str] | None,
        typer.Option(
            "--listen", help="Endpoint to listen on; repeatable (default tcp/0.0.0.0:7447)."
        ),
    ] = None,
    users: Annotated[
        Path | None,
        typer.Option("--users", help="Credentials file (user:password per line, users = roles)."),
    ] = None,
    tls_cert: Annotated[Path | None, typer.Option("--tls-cert", help="Certificate (PEM).")] = None,
    tls_key: Annotated[Path | None, typer.Option("--tls-key", help="Private key (PEM).")] = None,
    insecure: Annotated[
        bool, typer.Option("--insecure", help="Serve without --users: anyone may join.")
    ] = False,
    max_message_bytes: Annotated[
        int,
        typer.Option(
            "--max-message-bytes",
            min=1,
            help="Largest message let in: the run's cluster.max_message_bytes.",
        ),
    ] = ClusterConfig.max_message_bytes,
    metrics_port: Annotated[
        int | None,
        typer.Option(
            "--metrics-port",
            min=0,
            help="Serve gspl_router_clients on /metrics from this port (0 = any); off if unset.",
        ),
    ] = None,
) -> None:
    """Serve as the run's Zenoh router until SIGINT/SIGTERM.

    With --users only those users get in, each limited to what its role needs (replay
    serves queries, the learner alone puts weights, actors insert and read weights)."""
    import zenoh

    from common.run_dir import RunDir
    from services.router.service import RouterSettings, open_router, serve_router_metrics

    if users is None and not insecure:
        typer.echo(
            "error: the router needs --users (credentials and access control); "
            "--insecure serves an open router, for a trusted network only",
            err=True,
        )
        raise typer.Exit(2)
    endpoints = tuple(listen or ["tcp/0.0.0.0:7447"])
    settings = RouterSettings(run, endpoints, users, tls_cert, tls_key, max_message_bytes)
    if users is not None and tls_cert is None:
        log.warning("no TLS, passwords and data cross the network in clear")
    stop = stop_on_signals()
    try:
        RunDir.check_name(run)
        session = open_router(settings)
    except (ValueError, zenoh.ZError) as exc:
        typer.echo(f"error: cannot start the router: {exc}", err=True)
        raise typer.Exit(2) from None
    access = "credentials and access control" if users else "open (no credentials)"
    served = ""
    if metrics_port is not None:
        try:
            served = f" metrics={serve_router_metrics(session, metrics_port)}"
        except OSError as exc:
            session.close()
            typer.echo(f"error: cannot serve the router's metrics: {exc}", err=True)
            raise typer.Exit(2) from None
    announce(
        "gspl router ready: run=%s listen=%s %s%s", run, ",".join(settings.listen), access, served
    )
    try:
        stop.wait()
    finally:
        session.close()
