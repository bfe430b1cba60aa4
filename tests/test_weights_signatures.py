"""Ed25519 weights: an actor holding only the learner's public key applies the learner's
weights, refuses any other signature (another key, the old HMAC secret), and refuses a
recorded broadcast or reply once the learner has restarted under a new incarnation."""

from __future__ import annotations

import hashlib
import hmac
from pathlib import Path

import torch
from prometheus_client import CollectorRegistry

from common.config import load_config
from common.goal_graph import default_graph
from common.metrics import LearnerMetrics
from common.run_dir import RunDir
from common.run_secret import RunKeys
from common.signed_weights import Stamp, seal_weights
from common.signing import NONCE_BYTES, Signer, digest
from common.wire import Refusal, decode
from services.actor.service import ActorService
from services.actor.weights_inbox import WeightsInbox
from services.learner.service import LearnerService

RUN = "signatures"
KEYS = RunKeys.generate(RUN)
ACTOR_KEYS = RunKeys(RUN, KEYS.learner_public, KEYS.replay_public)
CFG = load_config("smoke", overrides=[f"run.name={RUN}"])
GRAPH = default_graph()


class Attachment:
    def __init__(self, data: bytes) -> None:
        self.data = data

    def to_bytes(self) -> bytes:
        return self.data


class FakeQuery:
    """What LearnerService._on_weights_query needs of a zenoh.Query."""

    def __init__(self, nonce: bytes | None) -> None:
        self.payload = None
        self.attachment = None if nonce is None else Attachment(nonce)
        self.replies: list[bytes] = []
        self.errors: list[bytes] = []

    def __enter__(self) -> FakeQuery:
        return self

    def __exit__(self, *exc: object) -> None:
        pass

    def reply(self, key: str, data: bytes) -> None:
        self.replies.append(data)

    def reply_err(self, data: bytes) -> None:
        self.errors.append(data)


class FakeLoop:
    def __init__(self) -> None:
        self.version = -1

    def load(self, msg) -> None:
        self.version = msg.version


def _learner(root: Path) -> LearnerService:
    metrics = LearnerMetrics(CollectorRegistry())
    service = LearnerService(CFG, RunDir(RUN, root), GRAPH, metrics, torch.device("cpu"), key=KEYS)
    service.publish()
    return service


def _broadcast(learner: LearnerService) -> bytes:
    assert learner._latest is not None
    stamp, body, body_digest = learner._latest
    return seal_weights(learner.signer, stamp, body_digest, body)


def _reply(learner: LearnerService, nonce: bytes | None) -> bytes:
    query = FakeQuery(nonce)
    learner._on_weights_query(query)  # type: ignore[arg-type]
    assert query.replies, query.errors
    return query.replies[0]


def _actor() -> tuple[ActorService, WeightsInbox, FakeLoop]:
    actor = ActorService(CFG, 0, ACTOR_KEYS, metrics_port=0)
    inbox = WeightsInbox(
        {n: tuple(t.shape) for n, t in _net_state().items()},
        CFG.cluster.max_message_bytes,
        ACTOR_KEYS.learner_public,
        actor._rejected,
    )
    return actor, inbox, FakeLoop()


def _net_state() -> dict[str, torch.Tensor]:
    from common.network import build_network
    from common.run_graph import run_graph

    return build_network(run_graph(CFG), CFG).state_dict()


def _rejected(actor: ActorService, reason: str) -> float | None:
    name = "gspl_actor_weights_rejected_total"
    return actor.registry.get_sample_value(name, {"reason": reason})


def test_an_actor_with_only_the_public_key_applies_the_learners_weights(tmp_path: Path) -> None:
    learner = _learner(tmp_path)
    actor, inbox, loop = _actor()
    assert actor.key.learner is None and actor.key.replay is None
    assert inbox.offer(_reply(learner, inbox.ask())) and actor._apply(inbox, loop)
    assert loop.version == learner.version == 0
    assert inbox.incarnation == learner.incarnation
    learner.publish()
    assert inbox.offer(_broadcast(learner)) and actor._apply(inbox, loop) and loop.version == 1
    for bad in (None, b"short", bytes(NONCE_BYTES + 1)):  # the reply must sign a nonce
        query = FakeQuery(bad)
        learner._on_weights_query(query)  # type: ignore[arg-type]
        assert not query.replies and decode(query.errors[0], expect=Refusal).reason == "malformed"


def test_weights_signed_with_another_key_or_the_hmac_secret_are_refused(tmp_path: Path) -> None:
    learner = _learner(tmp_path)
    actor, inbox, loop = _actor()
    assert inbox.offer(_reply(learner, inbox.ask())) and actor._apply(inbox, loop)
    assert learner._latest is not None
    stamp, body, body_digest = learner._latest
    newer = Stamp(stamp.incarnation, 7)
    secret = bytes(range(32))  # the run secret of old: HMAC-SHA256 over the body
    mac = hmac.new(secret, b"gspl weights v1\x00", hashlib.sha256)
    mac.update(len(RUN).to_bytes(2, "big") + RUN.encode() + body)
    for forged in (
        seal_weights(Signer.generate(RUN), newer, body_digest, body),  # another key
        seal_weights(
            Signer.generate(RUN), Stamp(stamp.incarnation, 7, inbox.ask()), digest(body), body
        ),
        b"GSPLMAC1" + mac.digest() + body,  # the HMAC format
        body,  # unsigned
    ):
        assert not inbox.offer(forged)
    assert _rejected(actor, "unauthenticated") == 4.0
    assert not actor._apply(inbox, loop) and loop.version == 0


def test_a_recorded_broadcast_is_refused_after_a_learner_restart(tmp_path: Path) -> None:
    first = _learner(tmp_path)
    actor, inbox, loop = _actor()
    recorded_reply = _reply(first, inbox.ask())
    assert inbox.offer(recorded_reply) and actor._apply(inbox, loop)
    first.publish()
    recorded = _broadcast(first)  # version 1 of the first incarnation
    assert inbox.offer(recorded) and actor._apply(inbox, loop) and loop.version == 1
    first.checkpoint()

    restarted = _learner(tmp_path)  # a new incarnation, resuming at version 2
    assert restarted.incarnation != first.incarnation and restarted.version == 2
    assert not inbox.offer(_broadcast(restarted))  # not confirmed yet: the actor asks
    assert inbox.wants_confirmation and _rejected(actor, "stale_incarnation") == 0.0
    assert inbox.offer(_reply(restarted, inbox.ask())) and actor._apply(inbox, loop)
    assert inbox.incarnation == restarted.incarnation and not inbox.wants_confirmation
    assert not inbox.offer(recorded) and _rejected(actor, "stale_incarnation") == 1.0
    assert not inbox.offer(recorded_reply) and _rejected(actor, "unknown_nonce") == 1.0
    assert not actor._apply(inbox, loop) and loop.version == 2

    # A restarted actor takes no broadcast before a fresh reply, so a recorded one of the
    # first incarnation never reaches its network.
    actor2, inbox2, loop2 = _actor()
    assert not inbox2.offer(recorded) and not actor2._apply(inbox2, loop2)
    assert inbox2.wants_confirmation and loop2.version == -1
    assert inbox2.offer(_reply(restarted, inbox2.ask())) and actor2._apply(inbox2, loop2)
    assert not inbox2.offer(recorded) and loop2.version == 2


def test_the_signatures_bench_times_every_scheme() -> None:
    from services.bench.signatures import run_signatures_bench

    result = run_signatures_bench(width=0.05, repeats=1)
    assert result["message_bytes"] > 0
    for row in ("hmac_sha256", "ed25519_digest", "ed25519_whole"):
        assert result[row]["sign_ms"] >= 0 and result[row]["verify_ms"] >= 0
    assert result["ed25519_reply"]["sign_ms"] >= 0
    replies = result["replies"]
    assert set(replies) == {"sample_batch_32", "sample_batch_128", "insert_ack"}
    for row in replies.values():
        assert row["bytes"] > 0 and row["sign_ms"] >= 0 and row["verify_ms"] >= 0
    assert replies["sample_batch_128"]["bytes"] > replies["sample_batch_32"]["bytes"]
