"""The actor's pieces without Zenoh: seeds, ids, the insert protocol client, the weights
hand-over and the transport-free acting loop."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from common.config import load_config
from common.goal_graph import default_graph
from common.model import QNetwork
from common.signed_weights import Stamp, seal_weights
from common.signing import Signer, digest
from common.wire import InsertReply, Refusal, StatsMessage, WeightsMessage, encode
from services.actor.actor_loop import ActorLoop, actor_seeds
from services.actor.outbox import (
    RATE_LIMIT_MAX_WAIT_S,
    InsertResult,
    InsertSender,
    Outbox,
    parse_insert_error,
    parse_insert_reply,
)
from services.actor.weights_inbox import WeightsInbox
from services.cli.actor_cmd import ACTOR_ID_ENV, resolve_actor_id


def test_actor_seeds_are_reproducible_and_distinct() -> None:
    a, again, other = actor_seeds(7, 0, 3), actor_seeds(7, 0, 3), actor_seeds(7, 1, 3)
    assert a.seed == again.seed and a.env_seeds == again.env_seeds
    assert len(set(a.env_seeds)) == 3 and not set(a.env_seeds) & set(other.env_seeds)
    assert a.seed != other.seed != actor_seeds(8, 0, 3).seed
    assert all(0 <= s < 2**32 for s in (a.seed, *a.env_seeds))
    draws = np.random.default_rng(a.goals).integers(1 << 30, size=4)
    assert (draws == np.random.default_rng(again.goals).integers(1 << 30, size=4)).all()
    assert not (draws == np.random.default_rng(a.policy).integers(1 << 30, size=4)).all()
    with pytest.raises(ValueError, match="actor id"):
        actor_seeds(0, -1, 1)


def test_actor_id_from_flag_env_or_hostname(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv(ACTOR_ID_ENV, raising=False)
    assert resolve_actor_id("12") == 12
    assert resolve_actor_id("auto", "deploy-actor-3") == 3
    assert resolve_actor_id("auto", "deploy_actor_14.local") == 14
    container = "3f2a9c81d0e7"
    crc = resolve_actor_id("auto", container)
    assert crc == resolve_actor_id("auto", container) and 0 <= crc < 2**31
    assert resolve_actor_id("auto", "actor7") != 7  # digits without a separator: hashed
    monkeypatch.setenv(ACTOR_ID_ENV, "5")
    assert resolve_actor_id("auto", "deploy-actor-3") == 5
    monkeypatch.setenv(ACTOR_ID_ENV, "five")
    with pytest.raises(ValueError, match="GSPL_ACTOR_ID must be a number"):
        resolve_actor_id("auto")
    with pytest.raises(ValueError, match="--id must be a number"):
        resolve_actor_id("-1")


@pytest.mark.parametrize(
    ("reply", "status", "wait"),
    [
        (InsertReply("stored", 40, 9, 0.0), "stored", 0.0),
        (InsertReply("duplicate", 40, 9, 0.0), "stored", 0.0),
        (InsertReply("rate_limited", 40, 9, 0.25), "refused", 0.25),
        (InsertReply("busy", 40, 9, 0.5), "refused", 0.5),
        (InsertReply("rate_limited", 40, 9, 1e9), "refused", 5.0),
        (InsertReply("finished", 40, 9, 0.0), "finished", 0.0),
    ],
)
def test_insert_replies(reply: InsertReply, status: str, wait: float) -> None:
    result = parse_insert_reply(encode(reply))
    assert (result.status, result.retry_after_s, result.run_env_steps) == (status, wait, 40)
    assert RATE_LIMIT_MAX_WAIT_S == 5.0


@pytest.mark.parametrize(
    "payload",
    [
        b'{"ok": true}',  # the JSON replies of wire version 1
        encode(StatsMessage(0, 0, 0, 0, 0.0, 0.0, {}, {})),
        b"\x00" * 5000,
    ],
)
def test_off_protocol_insert_replies_are_bad_replies(payload: bytes) -> None:
    assert parse_insert_reply(payload).status == "bad_reply"


def test_insert_errors_and_non_json() -> None:
    assert parse_insert_reply(b"\xff{").status == "bad_reply"
    malformed = encode(Refusal.of("malformed", "malformed episode: bad shape"))
    assert parse_insert_error(malformed).status == "rejected"
    assert parse_insert_error(b"malformed, as text").status == "unanswered"
    internal = parse_insert_error(encode(Refusal.of("internal", "OSError: disk full")))
    assert internal.status == "unanswered" and "disk full" in internal.detail


def test_outbox_blocks_when_full_until_confirmed() -> None:
    box, stop = Outbox(capacity=2), threading.Event()
    assert box.put(b"a", stop) and box.put(b"b", stop)
    added = threading.Event()
    worker = threading.Thread(target=lambda: box.put(b"c", stop) and added.set())
    worker.start()
    assert not added.wait(0.3) and len(box) == 2
    assert box.oldest(0.0) == b"a"
    box.pop()
    assert added.wait(5.0)
    worker.join()
    assert [box.oldest(0.0), len(box)] == [b"b", 2]
    stop.set()
    assert box.put(b"d", stop) is False and len(box) == 2
    box.pop()
    box.pop()
    assert box.oldest(0.01) is None and box.wait_empty(0.0)
    with pytest.raises(ValueError, match="capacity"):
        Outbox(0)


def test_sender_retries_until_stored_in_order() -> None:
    box, stop = Outbox(capacity=3), threading.Event()
    for payload in (b"e0", b"e1", b"e2"):
        box.put(payload, stop)
    script = {
        b"e0": [InsertResult("unanswered"), InsertResult("refused", 0.0), InsertResult("stored")],
        b"e1": [InsertResult("bad_reply"), InsertResult("rejected")],
        b"e2": [InsertResult("stored")],
    }
    sent: list[bytes] = []

    def send(payload: bytes) -> InsertResult:
        sent.append(payload)
        return script[payload].pop(0)

    seen: list[str] = []
    sender = InsertSender(box, send, lambda r: seen.append(r.status))
    sender.start()
    assert box.wait_empty(10.0)
    sender.stop()
    assert not sender.is_alive()
    assert sent == [b"e0", b"e0", b"e0", b"e1", b"e1", b"e2"]
    assert seen == ["unanswered", "refused", "stored", "bad_reply", "rejected", "stored"]


KEY = Signer.generate("parts")
INCARNATION = bytes(16)


def _sealed(body: bytes, version: int, nonce: bytes | None = None) -> bytes:
    stamp = Stamp(INCARNATION, version) if nonce is None else Stamp(INCARNATION, version, nonce)
    return seal_weights(KEY, stamp, digest(body), body)


def _weights(version: int, width: float = 0.125, nonce: bytes | None = None) -> bytes:
    net = QNetwork(default_graph().state_size, width, 0.04)
    message = WeightsMessage.from_state_dict(net.state_dict(), version, version * 10)
    return _sealed(encode(message), version, nonce)


def test_weights_inbox_keeps_only_newer_valid_weights() -> None:
    net = QNetwork(default_graph().state_size, 0.125, 0.04)
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items()}
    problems: list[tuple[str, str]] = []
    inbox = WeightsInbox(shapes, 64 * 1024 * 1024, KEY.verifier, lambda *p: problems.append(p))
    assert inbox.take() is None and inbox.newest_version == -1
    assert inbox.offer(_weights(3, nonce=inbox.ask())) and inbox.newest_version == 3
    assert not inbox.offer(_weights(3)) and not problems  # the same again: dropped, not counted
    assert not inbox.offer(_weights(2)) and problems.pop()[0] == "stale_version"
    assert inbox.offer(_weights(5))
    taken = inbox.take()
    assert taken is not None and (taken.version, taken.updates) == (5, 50)
    assert inbox.take() is None
    assert not inbox.offer(b"\x00\x01junk")
    assert not inbox.offer(encode(StatsMessage(0, 0, 0, 0, 0.0, 0.0, {}, {})))
    assert not inbox.offer(_sealed(encode(StatsMessage(0, 0, 0, 0, 0.0, 0.0, {}, {})), 6))
    assert not inbox.offer(_weights(9, width=0.25))
    assert [reason for reason, _ in problems] == [
        "unauthenticated",
        "unauthenticated",
        "malformed",
        "shape",
    ]
    assert "expected kind 'weights'" in problems[2][1]
    assert "the network needs" in problems[3][1] and inbox.newest_version == 5
    small = WeightsInbox(shapes, 1000, KEY.verifier, lambda *p: problems.append(p))
    assert not small.offer(_weights(1)) and problems[4][0] == "malformed"
    assert "exceeds 1000" in problems[4][1]


def test_sender_stops_after_finished() -> None:
    box, stop = Outbox(capacity=2), threading.Event()
    box.put(b"e0", stop)
    box.put(b"e1", stop)
    sender = InsertSender(box, lambda p: InsertResult("finished", run_env_steps=400))
    sender.start()
    assert sender.finished.wait(5.0)
    assert box.wait_empty(5.0)
    sender.stop()


def test_actor_loop_episodes_and_epsilon_rule() -> None:
    """Epsilon follows the run's env steps that replay reports, plus the actor's own steps
    since; the learner's update count plays no part (it was an estimate that went wrong
    whenever the measured ratio differed from the configured one, issue #9)."""
    cfg = load_config("smoke", overrides=["run.seed=3", "policy.eps_anneal_steps=1000"])
    loop = ActorLoop(cfg, actor_id=2)
    twin = ActorLoop(cfg, actor_id=2)
    try:
        assert loop.version == -1 and loop.run_steps() == 0 and loop.epsilon() == 1.0
        net = QNetwork(default_graph().state_size, cfg.model.width, cfg.model.heightmap_max_m)
        weights = WeightsMessage.from_state_dict(net.state_dict(), version=4, updates=100_000)
        loop.load(weights)
        twin.load(weights)
        assert loop.version == 4 and loop.run_steps() == 0
        loop.observe_run_steps(290)
        twin.observe_run_steps(290)
        assert loop.run_steps() == 290 and loop.epsilon() == pytest.approx(1.0 - 0.29)
        finished = []
        while len(finished) < 2:
            steps, done = loop.step()
            assert steps == cfg.env.num_envs
            finished += done
        twin_finished = []
        while len(twin_finished) < 2:
            twin_finished += twin.step()[1]
        for index, item in enumerate(finished[:2]):
            msg = item.message
            assert (msg.actor_id, msg.policy_version, msg.seed) == (2, 4, loop.seeds.seed)
            assert msg.episode_index == index and msg.episode.num_steps == item.outcome.steps
            assert msg.progress == item.outcome.progress
            twin_episode = twin_finished[index].message.episode
            assert (msg.episode.actions == twin_episode.actions).all()
            assert msg.episode.end_goal == twin_episode.end_goal
        assert finished[1].message.actor_env_steps == loop.env_steps
        assert loop.run_steps() == 290 + loop.env_steps
        loop.observe_run_steps(5000)  # other actors inserted meanwhile
        assert loop.run_steps() == 5000 and loop.epsilon() == 0.0
    finally:
        loop.close()
        twin.close()
