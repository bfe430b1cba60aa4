"""Zenoh sessions and the key expressions of a run.

Topology by default: Zenoh peer mode on loopback with multicast scouting off. The
replay service (the hub of the data flow) listens on the run's seed endpoint
(``cluster.zenoh_listen``, default ``tcp/127.0.0.1:7447``); every other process
listens on an ephemeral loopback port and connects to the seed, and gossip lets the
peers find each other, so a learner keeps reaching actors while replay restarts.
With ``cluster.zenoh_router`` set, every process is a client of that router instead:
it logs in with the user and password of the file ``GSPL_ZENOH_CREDENTIALS_FILE`` names
(one line ``user:password``; the user is the process's role, which the router's access
control is keyed by, see ``services.router.acl``), and a ``tls/`` router is checked
against the CA certificate ``cluster.zenoh_tls_ca``.

All keys live under ``gspl/<run>/``. Sessions must be opened after any fork.
"""

from __future__ import annotations

import ipaddress
import json
import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common.config import ClusterConfig, endpoint_host

SEED_ROLES = frozenset({"replay"})
"""Roles that listen on the seed endpoint in peer mode."""


@dataclass(frozen=True)
class Keys:
    """Key expressions of one run."""

    run: str

    @property
    def root(self) -> str:
        """Prefix of every key of the run."""
        return f"gspl/{self.run}"

    @property
    def episodes(self) -> str:
        """Actors put finished episodes (EpisodeMessage) here."""
        return f"{self.root}/replay/episodes"

    @property
    def sample(self) -> str:
        """Queryable of the replay service: SampleRequest in, SampleBatch out."""
        return f"{self.root}/replay/sample"

    @property
    def replay_status(self) -> str:
        """Queryable of the replay service: its fill and rate-limiter state (JSON)."""
        return f"{self.root}/replay/status"

    @property
    def weights(self) -> str:
        """The learner puts each new WeightsMessage here, signed with the run's key
        (``run_secret``); actors drop anything else."""
        return f"{self.root}/learner/weights"

    @property
    def weights_latest(self) -> str:
        """Queryable of the learner answering with the latest WeightsMessage, signed."""
        return f"{self.root}/learner/weights/latest"

    @property
    def act(self) -> str:
        """Queryable of the inference role (``cluster.inference = "central"``, in the
        learner's process): ActRequest in, ActReply out, sealed with the learner's key."""
        return f"{self.root}/inference/act"

    def stats(self, actor_id: int) -> str:
        """An actor's StatsMessage records."""
        return f"{self.root}/actor/{actor_id}/stats"

    @property
    def all_stats(self) -> str:
        """Every actor's stats."""
        return f"{self.root}/actor/*/stats"

    @property
    def plan(self) -> str:
        """Queryable of the planner service."""
        return f"{self.root}/planner/plan"

    def alive(self, role: str, ident: str | int = 0) -> str:
        """Liveliness token of one process."""
        return f"{self.root}/alive/{role}/{ident}"


CREDENTIALS_ENV = "GSPL_ZENOH_CREDENTIALS_FILE"
"""Environment variable naming the ``user:password`` file a router client logs in with."""
_MAX_CREDENTIALS_FILE = 4096


class CredentialsError(ValueError):
    """The Zenoh credentials file is missing or malformed; the text names the file."""


@dataclass(frozen=True)
class Credentials:
    """A Zenoh user and password (never printed)."""

    user: str
    password: str = field(repr=False)


def read_credentials(path: Path | str) -> Credentials:
    """The ``user:password`` that ``path`` holds (one line); raises CredentialsError."""
    path = Path(path)
    try:
        if not path.is_file():
            raise CredentialsError(f"{path}: the Zenoh credentials must be a regular file")
        with path.open("rb") as f:
            data = f.read(_MAX_CREDENTIALS_FILE + 1)
    except OSError as exc:
        raise CredentialsError(f"{path}: cannot read the Zenoh credentials: {exc}") from None
    lines = data.decode("utf-8", errors="replace").strip().splitlines()
    user, sep, password = lines[0].strip().partition(":") if len(lines) == 1 else ("", "", "")
    if len(data) > _MAX_CREDENTIALS_FILE or not sep or not user or not password:
        raise CredentialsError(f"{path}: Zenoh credentials must be one line 'user:password'")
    return Credentials(user, password)


def credentials_from_env(environ: Mapping[str, str] | None = None) -> Credentials | None:
    """The credentials of the file ``GSPL_ZENOH_CREDENTIALS_FILE`` names, or None if unset."""
    path = (os.environ if environ is None else environ).get(CREDENTIALS_ENV, "")
    return read_credentials(path) if path else None


def network_exposure(cluster: ClusterConfig, roles: set[str] | frozenset[str]) -> str:
    """A warning when these roles listen in peer mode beyond loopback, where nothing but
    the weights is authenticated; empty otherwise."""
    if cluster.zenoh_router or not roles & SEED_ROLES:
        return ""
    host = endpoint_host(cluster.zenoh_listen)
    try:
        loopback = host == "localhost" or ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name: it may resolve to any interface
        loopback = False
    if loopback or not host:  # no host: a local socket, not a network address
        return ""
    return (
        f"peer mode listens on {cluster.zenoh_listen}: any host that reaches it can insert "
        "episodes, answer queries and read the weights; use a router with --users "
        "(docs/security.md)"
    )


RX_SLACK_BYTES = 64 * 1024
"""Room a Zenoh message needs beyond its payload (key expression, headers)."""


def bound_messages(conf: zenoh.Config, max_message_bytes: int) -> None:
    """Make Zenoh drop any message larger than ``max_message_bytes`` (plus its headers) as
    it arrives, before it is reassembled in memory. Shared memory is turned off for that:
    a local peer's shared-memory buffer would bypass the bound, and every gspl message is
    small enough for loopback TCP."""
    conf.insert_json5(
        "transport/link/rx/max_message_size", json.dumps(max_message_bytes + RX_SLACK_BYTES)
    )
    conf.insert_json5("transport/shared_memory/enabled", "false")


def zenoh_config(
    cluster: ClusterConfig,
    roles: set[str] | frozenset[str],
    credentials: Credentials | None = None,
) -> zenoh.Config:
    """The Zenoh configuration of a process playing ``roles``; ``credentials`` log in to the
    router (they need ``cluster.zenoh_router``: peers on loopback do not authenticate)."""
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    bound_messages(conf, cluster.max_message_bytes)
    if credentials is not None and not cluster.zenoh_router:
        raise CredentialsError(
            f"{CREDENTIALS_ENV} is set but cluster.zenoh_router is not: credentials log in "
            "to a router, and peer mode has none"
        )
    if credentials is not None and set(roles) != {credentials.user}:
        raise CredentialsError(
            f"the router's access control is per role: a process logging in as "
            f"{credentials.user!r} must play that role alone, not {sorted(roles)}"
        )
    if cluster.zenoh_router:
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("connect/endpoints", json.dumps([cluster.zenoh_router]))
        if credentials is not None:
            login = {"user": credentials.user, "password": credentials.password}
            conf.insert_json5("transport/auth/usrpwd", json.dumps(login))
        if cluster.zenoh_tls_ca:
            tls = {"root_ca_certificate": cluster.zenoh_tls_ca}
            conf.insert_json5("transport/link/tls", json.dumps(tls))
        return conf
    conf.insert_json5("mode", json.dumps("peer"))
    if roles & SEED_ROLES:
        conf.insert_json5("listen/endpoints", json.dumps([cluster.zenoh_listen]))
    else:
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        conf.insert_json5("connect/endpoints", json.dumps([cluster.zenoh_listen]))
    return conf


def open_session(cluster: ClusterConfig, roles: set[str] | frozenset[str]) -> zenoh.Session:
    """Open a Zenoh session for a process playing ``roles`` (e.g. {"replay", "learner"}),
    logging in with the credentials of ``GSPL_ZENOH_CREDENTIALS_FILE`` when it is set."""
    return zenoh.open(zenoh_config(cluster, roles, credentials_from_env()))
