"""Zenoh sessions and the key expressions of a run.

Topology by default: Zenoh peer mode on loopback with multicast scouting off. The
replay service (the hub of the data flow) listens on the run's seed endpoint
(``cluster.zenoh_listen``, default ``tcp/127.0.0.1:7447``); every other process
listens on an ephemeral loopback port and connects to the seed, and gossip lets the
peers find each other, so a learner keeps reaching actors while replay restarts.
With ``cluster.zenoh_router`` set, every process is a client of that router instead.

All keys live under ``gspl/<run>/``. Sessions must be opened after any fork.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

import zenoh

from common.config import ClusterConfig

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

    @property
    def all_alive(self) -> str:
        """Every liveliness token of the run."""
        return f"{self.root}/alive/**"


def zenoh_config(cluster: ClusterConfig, roles: set[str] | frozenset[str]) -> zenoh.Config:
    """The Zenoh configuration of a process playing ``roles``."""
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    if cluster.zenoh_router:
        conf.insert_json5("mode", json.dumps("client"))
        conf.insert_json5("connect/endpoints", json.dumps([cluster.zenoh_router]))
        return conf
    conf.insert_json5("mode", json.dumps("peer"))
    if roles & SEED_ROLES:
        conf.insert_json5("listen/endpoints", json.dumps([cluster.zenoh_listen]))
    else:
        conf.insert_json5("listen/endpoints", json.dumps(["tcp/127.0.0.1:0"]))
        conf.insert_json5("connect/endpoints", json.dumps([cluster.zenoh_listen]))
    return conf


def open_session(cluster: ClusterConfig, roles: set[str] | frozenset[str]) -> zenoh.Session:
    """Open a Zenoh session for a process playing ``roles`` (e.g. {"replay", "learner"})."""
    return zenoh.open(zenoh_config(cluster, roles))
