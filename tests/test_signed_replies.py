"""Replay's replies are sealed with its key for each query's nonce: in peer mode a rogue local
peer answering insert, sample and status queries (with its own key, unsigned, or with a
recorded reply of replay's) is refused and counted by reason, a genuine replay accepted."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
import zenoh
from prometheus_client import CollectorRegistry

from common.bus import Keys, open_session
from common.config import ClusterConfig, load_config
from common.metrics import LearnerMetrics, ReplayMetrics
from common.run_dir import RunDir
from common.run_graph import run_graph
from common.run_secret import RunKeys
from common.signed_replies import (
    OVERHEAD,
    ReplyKind,
    ReplyRejected,
    new_nonce,
    open_reply,
    seal_reply,
)
from common.signing import Signer
from common.wire import (
    EpisodeMessage,
    InsertReply,
    Refusal,
    RunStatus,
    SampleBatch,
    decode,
    encode,
)
from services.actor.service import ActorService
from services.learner.service import LearnerService
from services.replay.service import ReplayService
from services.replay.synthetic import synthetic_episode
from tests.cluster_testing import free_port

pytestmark = pytest.mark.timeout(120)

RUN = "signed"
KEYS = RunKeys.generate(RUN)
REPLAY = KEYS.signer("replay")
ROGUE = Signer.generate(RUN)
"""A local peer's own key, for the run's name."""
ACTOR_KEYS = RunKeys(RUN, KEYS.learner_public, KEYS.replay_public)
CFG = load_config(
    "smoke", overrides=[f"run.name={RUN}", "run.max_height=2", "learner.batch_size=8"]
)
GRAPH = run_graph(CFG)
STATUS = RunStatus(10**9, 1, 0, 0, 0, True, 1.0, 1.0, {}, {}, {}, {})
FORGED: dict[str, tuple[ReplyKind, bytes]] = {
    "insert": (InsertReply, encode(InsertReply("finished", 10**9, 1, 0.0))),
    "insert_refusal": (Refusal, encode(Refusal.of("malformed", "forged"))),
    "sample": (SampleBatch, encode(SampleBatch(0, {}))),
    "sample_refusal": (Refusal, encode(Refusal.of("finished", "forged"))),
    "status": (RunStatus, encode(STATUS)),
}
"""What a rogue answers each query with: the most harmful reply of each kind."""
FORGERIES = {"rogue_key": "bad_signature", "unsigned": "unsigned", "recorded": "wrong_nonce"}
"""How a reply is forged, and the reason it is refused for."""


def forge(how: str, kind: ReplyKind, body: bytes, nonce: bytes) -> bytes:
    if how == "rogue_key":
        return seal_reply(ROGUE, nonce, kind, body)
    if how == "recorded":  # replay's own signature, for another query
        return seal_reply(REPLAY, new_nonce(), kind, body)
    return body


# -- the envelope -------------------------------------------------------------------------------


def test_a_reply_opens_only_with_replays_key_its_kind_and_its_nonce() -> None:
    nonce, body = new_nonce(), encode(STATUS)
    sealed = seal_reply(REPLAY, nonce, RunStatus, body)
    assert len(sealed) == len(body) + OVERHEAD
    opened = open_reply(KEYS.replay_public, nonce, RunStatus, sealed, len(body))
    assert decode(opened, expect=RunStatus) == STATUS
    cases = [
        ("too_large", nonce, RunStatus, sealed, len(body) - 1),
        ("unsigned", nonce, RunStatus, body, 1 << 20),
        ("bad_signature", nonce, RunStatus, seal_reply(ROGUE, nonce, RunStatus, body), 1 << 20),
        ("bad_signature", nonce, InsertReply, sealed, 1 << 20),  # signed as another kind
        ("wrong_nonce", new_nonce(), RunStatus, sealed, 1 << 20),
    ]
    for reason, asked, kind, payload, max_bytes in cases:
        with pytest.raises(ReplyRejected) as caught:
            open_reply(KEYS.replay_public, asked, kind, payload, max_bytes)
        assert caught.value.reason == reason
    with pytest.raises(ValueError, match="16 bytes"):
        seal_reply(REPLAY, b"short", RunStatus, body)


# -- peer mode ----------------------------------------------------------------------------------


class Rogue:
    """A local peer that answers replay's queries in its place."""

    def __init__(self, session: zenoh.Session) -> None:
        self.how, self.refuse = "unsigned", False
        keys = Keys(RUN)
        self._declared = [
            session.declare_queryable(key, lambda q, name=name: self._answer(q, name))
            for key, name in ((keys.episodes, "insert"), (keys.sample, "sample"))
        ]
        self._declared.append(
            session.declare_queryable(keys.replay_status, lambda q: self._answer(q, "status"))
        )

    def _answer(self, query: zenoh.Query, name: str) -> None:
        nonce = b"" if query.attachment is None else query.attachment.to_bytes()
        refusal = self.refuse and name != "status"
        kind, body = FORGED[f"{name}_refusal" if refusal else name]
        payload = forge(self.how, kind, body, nonce)
        with query:
            if refusal:
                query.reply_err(payload)
            else:
                query.reply(query.key_expr, payload)

    def close(self) -> None:
        for queryable in self._declared:
            queryable.undeclare()


@pytest.fixture(scope="module")
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture(scope="module")
def server(endpoint: str) -> Iterator[zenoh.Session]:
    """The session of whatever serves replay's keys (it listens, as replay does)."""
    session = open_session(ClusterConfig(zenoh_listen=endpoint), {"replay"})
    yield session
    session.close()


@pytest.fixture(scope="module")
def client(endpoint: str, server: zenoh.Session) -> Iterator[zenoh.Session]:
    """The session of the learner and the actor under test."""
    session = open_session(ClusterConfig(zenoh_listen=endpoint), {"learner", "actor"})
    yield session
    session.close()


@pytest.fixture(scope="module")
def learner(tmp_path_factory: pytest.TempPathFactory) -> tuple[LearnerService, CollectorRegistry]:
    registry = CollectorRegistry()
    run = RunDir(RUN, tmp_path_factory.mktemp("learner"))
    service = LearnerService(
        CFG, run, GRAPH, LearnerMetrics(registry), torch.device("cpu"), key=KEYS
    )
    return service, registry


def rejected(registry: CollectorRegistry, role: str, kind: str, reason: str) -> float:
    value = registry.get_sample_value(
        f"gspl_{role}_replies_rejected_total", {"kind": kind, "reason": reason}
    )
    assert value is not None
    return value


def wait_served(session: zenoh.Session, key: str) -> None:
    """Wait until a query on ``key`` gets some reply (the peers have met)."""
    deadline = time.monotonic() + 30
    while not list(session.get(key, attachment=new_nonce(), timeout=1.0)):
        assert time.monotonic() < deadline, f"nobody answers on {key}"


class Steps:
    """What an actor loop was told of the run's env steps."""

    def __init__(self) -> None:
        self.seen: list[int] = []

    def observe_run_steps(self, run_env_steps: int) -> None:
        self.seen.append(run_env_steps)


def episode_payload(index: int) -> bytes:
    episode = synthetic_episode(np.random.default_rng(index), GRAPH, 8)
    return encode(EpisodeMessage(episode, 0, 0, 0, 8 * (index + 1), index, 0.0, 0.07))


def poll_status_once(learner: LearnerService, session: zenoh.Session) -> None:
    """One round of the learner's status poller."""
    learner._stop.clear()
    poller = threading.Thread(target=learner._poll_status, args=(session,))
    poller.start()
    time.sleep(0.5)
    learner._stop.set()
    poller.join()


@pytest.mark.parametrize("how", list(FORGERIES))
def test_a_rogue_peers_replies_are_refused_and_counted(
    server: zenoh.Session,
    client: zenoh.Session,
    learner: tuple[LearnerService, CollectorRegistry],
    how: str,
) -> None:
    reason, keys = FORGERIES[how], Keys(RUN)
    service, registry = learner
    actor = ActorService(CFG, 0, ACTOR_KEYS)
    rogue = Rogue(server)
    rogue.how = how
    try:
        wait_served(client, keys.replay_status)
        before = {k: rejected(registry, "learner", k, reason) for k in ("sample", "status")}
        # inserts: a false "finished" with a false env-step count, and a false rejection
        for refuse in (False, True):
            rogue.refuse = refuse
            result = actor._insert(client, episode_payload(0))
            assert (result.status, result.run_env_steps) == ("unanswered", -1), result
        assert rejected(actor.registry, "actor", "insert", reason) == 2
        # the actor's status before acting: a false env-step count is never observed
        steps, stop = Steps(), threading.Event()
        waiter = threading.Thread(target=actor._await_run_steps, args=(client, steps, stop))
        waiter.start()
        time.sleep(0.5)
        stop.set()
        waiter.join()
        assert steps.seen == [] and rejected(actor.registry, "actor", "status", reason) >= 1
        # samples: a forged batch, and a forged "finished" that would end the run
        for refuse in (False, True):
            rogue.refuse = refuse
            assert service.fetcher.fetch_one(client) == "no_reply"
        assert rejected(registry, "learner", "sample", reason) == before["sample"] + 2
        # the learner's status poller: a false "finished" is never taken
        service.status = None
        poll_status_once(service, client)
        assert service.status is None
        assert rejected(registry, "learner", "status", reason) >= before["status"] + 1
    finally:
        rogue.close()


def test_a_genuine_replays_replies_are_accepted(
    tmp_path: Path,
    server: zenoh.Session,
    client: zenoh.Session,
    learner: tuple[LearnerService, CollectorRegistry],
) -> None:
    service, registry = learner
    actor = ActorService(CFG, 0, ACTOR_KEYS)
    replay = ReplayService(
        CFG, RunDir(RUN, tmp_path), GRAPH, ReplayMetrics(CollectorRegistry()), key=KEYS
    )
    replay.start(server)
    try:
        wait_served(client, Keys(RUN).replay_status)
        assert service.fetcher.fetch_one(client) == "not_ready"  # a signed refusal
        for i in range(7):  # 56 steps, beyond learning_starts
            result = actor._insert(client, episode_payload(i))
            assert (result.status, result.run_env_steps) == ("stored", 8 * (i + 1)), result
        steps, stop = Steps(), threading.Event()
        actor._await_run_steps(client, steps, stop)
        assert steps.seen == [56]
        batch = service.fetcher.fetch_one(client)
        assert not isinstance(batch, str), batch
        assert batch.reward.shape[0] == CFG.learner.batch_size
        service.status = None
        poll_status_once(service, client)
        assert service.status is not None and service.status.env_steps == 56
        for reason in FORGERIES.values():
            assert rejected(actor.registry, "actor", "insert", reason) == 0
        # a query without a nonce has nothing to bind a signature to: refused, unsigned
        replies = list(client.get(Keys(RUN).replay_status, timeout=5.0))
        assert len(replies) == 1 and replies[0].err is not None
        refusal = decode(replies[0].err.payload.to_bytes(), expect=Refusal)
        assert refusal.reason == "malformed" and "nonce" in refusal.detail
    finally:
        replay.close()
