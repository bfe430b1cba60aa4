"""Zenoh drops a message beyond ``cluster.max_message_bytes`` as it arrives, in peer mode
and at the router, even from a peer whose own configuration would use shared memory."""

from __future__ import annotations

import json

import pytest
import zenoh

from common.bus import RX_SLACK_BYTES, zenoh_config
from common.config import ClusterConfig
from services.router.service import RouterSettings, open_router, router_config
from tests.cluster_testing import free_port, wait_for

pytestmark = pytest.mark.slow
LIMIT = 200_000
SMALL, LARGE, LAST = 100_000, 1_000_000, 150_000


def hostile_peer(connect: str) -> zenoh.Session:
    """A peer with Zenoh's defaults (shared memory on, a 1 GiB receive bound)."""
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("connect/endpoints", json.dumps([connect]))
    return zenoh.open(conf)


def sizes_received(receiver: zenoh.Session, sender: zenoh.Session) -> tuple[list, list]:
    """Sizes of what a subscriber and a queryable of ``receiver`` get when ``sender`` puts
    and asks with a small, a large and a last payload, in that order."""
    puts: list[int] = []
    queries: list[int] = []

    def on_query(query: zenoh.Query) -> None:
        with query:
            queries.append(len(query.payload) if query.payload is not None else 0)
            query.reply(query.key_expr, b"ok")

    sub = receiver.declare_subscriber("bound/put", lambda s: puts.append(len(s.payload)))
    queryable = receiver.declare_queryable("bound/ask", on_query)
    publisher = sender.declare_publisher("bound/put")
    wait_for("the subscriber", lambda: (publisher.put(b"p"), bool(puts))[1], 10.0)

    def answered() -> bool:
        return any(r.ok is not None for r in sender.get("bound/ask", payload=b"q", timeout=1.0))

    wait_for("the queryable", answered, 10.0)
    for size in (SMALL, LARGE, LAST):
        publisher.put(b"x" * size)
        list(sender.get("bound/ask", payload=b"y" * size, timeout=3.0))
    wait_for(
        "the last payload",
        lambda: LAST in puts and LAST in queries,
        10.0,
    )
    sub.undeclare()
    queryable.undeclare()
    return [n for n in puts if n > 1], [n for n in queries if n > 1]  # less the probes


def test_every_gspl_session_and_the_router_bound_messages_without_shared_memory() -> None:
    router = router_config(RouterSettings("bound", ("tcp/127.0.0.1:0",), max_message_bytes=LIMIT))
    peer = zenoh_config(ClusterConfig(max_message_bytes=LIMIT), {"actor"})
    client = zenoh_config(ClusterConfig(zenoh_router="tcp/127.0.0.1:1"), {"learner"})
    for conf, bound in ((router, LIMIT), (peer, LIMIT), (client, ClusterConfig.max_message_bytes)):
        assert conf.get_json("transport/shared_memory/enabled") == "false"
        assert (
            json.loads(conf.get_json("transport/link/rx/max_message_size"))
            == bound + RX_SLACK_BYTES
        )


def test_a_peer_drops_what_exceeds_its_bound() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cluster = ClusterConfig(zenoh_listen=endpoint, max_message_bytes=LIMIT)
    receiver = zenoh.open(zenoh_config(cluster, {"replay"}))
    sender = hostile_peer(endpoint)
    try:
        assert sizes_received(receiver, sender) == ([SMALL, LAST], [SMALL, LAST])
    finally:
        sender.close()
        receiver.close()


def test_the_router_drops_what_exceeds_its_bound() -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = open_router(RouterSettings("bound", (endpoint,), max_message_bytes=LIMIT))
    roomy = ClusterConfig(zenoh_router=endpoint, max_message_bytes=10 * LARGE)
    receiver = zenoh.open(zenoh_config(roomy, {"replay"}))
    sender = zenoh.open(zenoh_config(roomy, {"actor"}))
    try:
        assert sizes_received(receiver, sender) == ([SMALL, LAST], [SMALL, LAST])
    finally:
        sender.close()
        receiver.close()
        router.close()
