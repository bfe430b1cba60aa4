"""`gspl actor --id N`: one actor process of a distributed run.

It loads the run's public keys first (``runs/<name>/learner.pub`` and ``replay.pub`` under
``--root``, or the files ``GSPL_LEARNER_PUB_FILE`` and ``GSPL_REPLAY_PUB_FILE`` name) and
applies only weights the learner signed, and replay replies replay signed; without them it
exits with status 2 before any work.
"""

from __future__ import annotations

import os
import socket
import zlib
from pathlib import Path
from typing import Annotated

import typer

from common.logs import setup_logging
from services.cli.choices import DEFAULT_PRESET
from services.cli.config_cmd import (
    ConfigFileOption,
    OverridesOption,
    PresetOption,
    RootOption,
    resolve_config,
)
from services.cli.services_cmd import load_run_keys
from services.cli.signals import stop_on_signals

ACTOR_ID_ENV = "GSPL_ACTOR_ID"


def resolve_actor_id(text: str, hostname: str | None = None) -> int:
    """An actor id from ``--id``: a number, or ``auto``: the ``GSPL_ACTOR_ID`` variable,
    else the trailing number of the hostname (``actor-3`` -> 3), else a 31-bit CRC of the
    hostname (compose replicas, whose hostname is their container id)."""
    if text != "auto":
        if not text.isdigit():
            raise ValueError(f"--id must be a number >= 0 or 'auto', got {text!r}")
        return int(text)
    env = os.environ.get(ACTOR_ID_ENV, "")
    if env:
        if not env.isdigit():
            raise ValueError(f"{ACTOR_ID_ENV} must be a number >= 0, got {env!r}")
        return int(env)
    host = hostname if hostname is not None else socket.gethostname()
    stem = host.split(".")[0]
    digits = stem[len(stem.rstrip("0123456789")) :]
    if digits and len(digits) < len(stem) and stem[-len(digits) - 1] in "-_":
        return int(digits)
    return zlib.crc32(host.encode()) & 0x7FFFFFFF


def actor(
    actor_id: Annotated[
        str, typer.Option("--id", help="Actor id: a number, or auto (env GSPL_ACTOR_ID/hostname).")
    ],
    run: Annotated[str, typer.Option("--run", help="Run name (the key prefix).")] = "local",
    preset: PresetOption = DEFAULT_PRESET,
    config_file: ConfigFileOption = None,
    overrides: OverridesOption = None,
    metrics_port: Annotated[
        int | None,
        typer.Option("--metrics-port", help="First /metrics port tried (default cluster's)."),
    ] = None,
    root: RootOption = Path("runs"),
) -> None:
    """Run one actor: PyBullet episodes with the learner's weights, sent to replay."""
    try:
        ident = resolve_actor_id(actor_id)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    setup_logging(f"actor-{ident}")
    cfg = resolve_config(preset, config_file, [f"run.name={run}", *(overrides or [])])
    key = load_run_keys(cfg.run.name, root, [])
    from common.thread_plan import apply_openmp_defaults

    apply_openmp_defaults()  # before torch loads: an actor shares its cores by design
    import zenoh

    from common.bus import CredentialsError, credentials_from_env
    from services.actor.ack_log import open_ack_log
    from services.actor.service import ActorService

    try:
        credentials_from_env()
    except CredentialsError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    stop = stop_on_signals()
    try:
        with open_ack_log(cfg, root / cfg.run.name, ident) as acks:
            ActorService(cfg, ident, key, metrics_port, acks).run(stop)
    except zenoh.ZError as exc:  # refused credentials, an unreachable router
        typer.echo(f"error: cannot join the run over Zenoh: {exc}", err=True)
        raise typer.Exit(2) from None
