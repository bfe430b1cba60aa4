"""A Zenoh router for a deployed run, from the Python binding (no zenohd needed).

Every gspl process of the run is then a client of it (``cluster.zenoh_router``). With a
credentials file (lines ``user:password``, one per role) the router admits only those
users and applies the run's access control (``services.router.acl``); with a certificate
and key it serves ``tls/`` endpoints. Without credentials it is an open router, for a
trusted network only.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import zenoh
from prometheus_client import CollectorRegistry

from common.bus import bound_messages
from common.config import ClusterConfig
from common.metrics import RouterMetrics, start_metrics_server
from services.router.acl import ROLE_USERS, access_control


@dataclass(frozen=True)
class RouterSettings:
    """What a router listens on and how it admits clients."""

    run: str
    listen: tuple[str, ...]
    users_file: Path | None = None
    tls_certificate: Path | None = None
    tls_private_key: Path | None = None
    max_message_bytes: int = ClusterConfig.max_message_bytes
    """Largest message the router takes in (the run's ``cluster.max_message_bytes``)."""


def check_users_file(path: Path) -> list[str]:
    """The user names of a router credentials file; raises ValueError naming the problem
    (unreadable, a line that is not ``user:password``, a user without a role)."""
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the router credentials: {exc}") from None
    users = []
    for number, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        user, sep, password = line.strip().partition(":")
        if not sep or not user or not password:
            raise ValueError(f"{path}:{number}: expected 'user:password'")
        if user not in ROLE_USERS:
            raise ValueError(
                f"{path}:{number}: user {user!r} is not a role ({', '.join(ROLE_USERS)})"
            )
        users.append(user)
    if not users:
        raise ValueError(f"{path}: no credentials")
    return users


def router_config(settings: RouterSettings) -> zenoh.Config:
    """The Zenoh configuration of the run's router; raises ValueError for bad settings."""
    if not settings.listen:
        raise ValueError("a router needs at least one listen endpoint")
    tls_wanted = any(e.startswith("tls/") for e in settings.listen)
    tls_given = settings.tls_certificate is not None and settings.tls_private_key is not None
    if tls_wanted != tls_given:
        raise ValueError(
            "tls/ endpoints need --tls-cert and --tls-key, and those need a tls/ endpoint"
        )
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps(list(settings.listen)))
    conf.insert_json5("scouting/multicast/enabled", "false")
    bound_messages(conf, settings.max_message_bytes)
    if tls_given:
        for path in (settings.tls_certificate, settings.tls_private_key):
            if not Path(path).is_file():  # type: ignore[arg-type]
                raise ValueError(f"{path}: no such file")
        tls = {
            "listen_certificate": str(settings.tls_certificate),
            "listen_private_key": str(settings.tls_private_key),
        }
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if settings.users_file is not None:
        check_users_file(settings.users_file)
        auth = {"dictionary_file": str(settings.users_file)}
        conf.insert_json5("transport/auth/usrpwd", json.dumps(auth))
        conf.insert_json5("access_control", json.dumps(access_control(settings.run)))
    return conf


def open_router(settings: RouterSettings) -> zenoh.Session:
    """Start the router (it serves until the session is closed)."""
    return zenoh.open(router_config(settings))


def client_count(session: zenoh.Session) -> int:
    """Client sessions connected to the router ``session`` now."""
    return sum(1 for t in session.info.transports() if t.whatami == zenoh.WhatAmI.CLIENT)


def serve_router_metrics(session: zenoh.Session, first_port: int) -> str:
    """Serve the router's metrics from the first free port from ``first_port``; the URL."""
    registry = CollectorRegistry()
    RouterMetrics(registry, lambda: client_count(session))
    return start_metrics_server(first_port, registry)[1]
