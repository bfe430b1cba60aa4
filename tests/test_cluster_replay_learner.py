"""Replay, learner and planner as real processes on loopback: the insert protocol and its
rate limit, restore after a restart, learner resume with carried-on versions, malformed
input on every served key, planner answers, replay's replies signed for each query's nonce."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zenoh

from common.batch import batch_from_arrays
from common.bus import Keys, open_session
from common.config import ClusterConfig, load_config
from common.goal_graph import AbstractState, default_graph
from common.metrics import scrape
from common.run_secret import RunKeys, create_secret
from common.signed_replies import ReplyKind, new_nonce, open_reply
from common.signed_weights import open_weights
from common.wire import (
    EpisodeMessage,
    InsertReply,
    Refusal,
    RunStatus,
    SampleBatch,
    SampleRequest,
    WeightsMessage,
    WireError,
    decode,
    encode,
)
from services.replay.core import insert_slack_steps
from services.replay.synthetic import synthetic_episode
from tests.cluster_testing import free_port

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]

REPO = Path(__file__).resolve().parents[1]
GRAPH = default_graph()
NONCE = bytes(range(1, 17))
"""The nonce this test attaches to its latest-weights queries."""
START_S = 90.0  # a process start (torch and zenoh imports) on 2 busy cores
# A tiny, fast learner: 0.03 width and batches of 2 make an update well under a second.
FAST_LEARNER = [
    "model.width=0.03",
    "learner.batch_size=2",
    "learner.publish_every_updates=1",
    "run.torch_threads=1",
]


def wait_until(condition: Callable[[], object], timeout: float, what: str) -> object:
    """Poll ``condition`` until it returns a truthy value; fail naming ``what``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


class Service:
    """A `gspl` service subprocess whose stderr is collected line by line."""

    def __init__(self, args: list[str]) -> None:
        self.args = args
        self.lines: list[str] = []
        self.url = ""
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "services.cli.main", *args],
            cwd=REPO,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def output(self) -> str:
        return "\n".join(self.lines[-40:])

    def wait_ready(self) -> str:
        def ready() -> str:
            if self.proc.poll() is not None:
                raise AssertionError(f"{self.args[0]} exited early:\n{self.output()}")
            for line in self.lines:
                if " ready: " in line:
                    return line.split("metrics=")[1].split()[0]
            return ""

        self.url = str(wait_until(ready, START_S, f"{self.args[0]} to be ready"))
        return self.url

    def metric(self, name: str) -> float:
        return scrape(self.url).get(name, 0.0)

    def stop(self) -> int:
        """SIGTERM and wait; the exit code."""
        self.proc.send_signal(signal.SIGTERM)
        try:
            return self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise AssertionError(f"{self.args[0]} ignored SIGTERM:\n{self.output()}") from None

    def alive(self) -> bool:
        return self.proc.poll() is None


class Cluster:
    """Services of one test: unique ports, a tmp runs root, a client session."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.services: list[Service] = []
        self._session: zenoh.Session | None = None

    def start(self, command: list[str], run: str, sets: list[str] = ()) -> Service:
        create_secret(self.root / run)  # as `gspl up` does; the learner and replay sign
        args = [
            *command,
            "--run",
            run,
            "--preset",
            "smoke",
            "--root",
            str(self.root),
            "--metrics-port",
            str(free_port()),
            "--set",
            f"cluster.zenoh_listen={self.endpoint}",
            "--set",
            "run.max_height=2",  # the synthetic episodes have 8 steps: (m + 1) * H = 10
        ]
        for s in sets:
            args += ["--set", s]
        service = Service(args)
        self.services.append(service)
        service.wait_ready()
        return service

    def weights(self, run: str, body: bytes) -> WeightsMessage:
        """A weights reply of run ``run``'s learner to NONCE, its signature checked."""
        stamp, message = open_weights(RunKeys.load(run, self.root).learner_public, body)
        assert stamp.nonce == NONCE
        return decode(message, expect=WeightsMessage)

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            self._session = open_session(ClusterConfig(zenoh_listen=self.endpoint), {"test"})
        return self._session

    def query(
        self,
        key: str,
        payload: bytes | str | None = None,
        timeout: float = 10.0,
        attachment: bytes | None = None,
    ) -> list[tuple[bool, bytes]]:
        """(ok, payload) of every reply."""
        out = []
        replies = self.session.get(key, payload=payload, attachment=attachment, timeout=timeout)
        for reply in replies:
            if reply.ok is not None:
                out.append((True, reply.ok.payload.to_bytes()))
            else:
                out.append((False, reply.err.payload.to_bytes()))
        return out

    def query_one(
        self, key: str, payload: bytes | str | None = None, attachment: bytes | None = None
    ) -> tuple[bool, bytes]:
        """The single reply to a query, retried while nobody answers (a peer reconnecting)."""
        replies = wait_until(
            lambda: self.query(key, payload, attachment=attachment), 30.0, f"an answer on {key}"
        )
        assert len(replies) == 1, replies
        return replies[0]

    def ask_replay(
        self, keys: Keys, key: str, kind: ReplyKind, payload: bytes | None = None
    ) -> tuple[bool, bytes]:
        """The single reply of run ``keys.run``'s replay to a query with a fresh nonce, its
        signature checked: ``kind`` if ok, else a Refusal."""
        nonce = new_nonce()
        ok, sealed = self.query_one(key, payload, attachment=nonce)
        verifier = RunKeys.load(keys.run, self.root).replay_public
        return ok, bytes(open_reply(verifier, nonce, kind if ok else Refusal, sealed, 1 << 26))

    def close(self) -> None:
        if self._session is not None:
            self._session.close()
        for service in self.services:
            if service.alive():
                service.proc.kill()
            service.proc.wait(timeout=10)


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    c = Cluster(tmp_path / "runs")
    try:
        yield c
    finally:
        c.close()


def episode_message(rng: np.random.Generator, index: int, steps: int = 8) -> EpisodeMessage:
    episode = synthetic_episode(rng, GRAPH, steps)
    return EpisodeMessage(episode, 0, 0, 0, steps * (index + 1), index, 0.0, 0.07)


def insert(cluster: Cluster, keys: Keys, message: EpisodeMessage) -> InsertReply:
    ok, body = cluster.ask_replay(keys, keys.episodes, InsertReply, encode(message))
    assert ok, body
    return decode(body, expect=InsertReply)


def status(cluster: Cluster, keys: Keys) -> RunStatus:
    ok, body = cluster.ask_replay(keys, keys.replay_status, RunStatus)
    assert ok
    return decode(body, expect=RunStatus)


def test_replay_limits_inserts_and_restores_its_episodes_after_a_restart(cluster: Cluster):
    cfg = load_config("smoke", overrides=["run.max_height=2"])
    # The limiter's numbers for the smoke preset at H = 2: spi 32 * 0.4, learning_starts
    # 40 steps and an insert slack of 2 longest episodes (10 steps) per actor (2).
    assert cfg.replay.samples_per_insert == 12.8
    assert cfg.learner.learning_starts == 40
    assert insert_slack_steps(cfg) == 40
    # Without a learner S = 0, so an insert goes while 0 >= 12.8 * (I - 40), i.e. while
    # I <= 40 steps beyond the first 40: eleven 8-step episodes (I = 40 before the
    # eleventh), and the twelfth (I = 48) is refused.
    keys = Keys("restore")
    replay = cluster.start(["replay"], "restore")
    rng = np.random.default_rng(0)
    sent = [episode_message(rng, i) for i in range(11)]
    for i, message in enumerate(sent):
        assert insert(cluster, keys, message) == InsertReply("stored", 8 * (i + 1), i + 1, 0.0)
    refused = insert(cluster, keys, episode_message(rng, 11))
    assert refused.status == "rate_limited" and refused.retry_after_s > 0
    assert refused.env_steps == 88
    # A resend (its confirmation lost) is confirmed again but not stored twice, even
    # while the limiter holds new inserts back.
    assert insert(cluster, keys, sent[3]) == InsertReply("duplicate", 88, 11, 0.0)
    before = status(cluster, keys)
    assert (before.stored_episodes, before.stored_steps, before.episodes) == (11, 88, 11)
    assert before.env_steps == 88 and not before.finished
    assert replay.metric('gspl_replay_rate_limited_total{side="insert"}') == 1
    assert replay.metric("gspl_replay_inserts_total") == 11
    assert replay.metric("gspl_replay_duplicate_episodes_total") == 1
    assert replay.stop() == 0

    replay = cluster.start(["replay"], "restore")
    wait_until(
        lambda: (
            replay.metric("gspl_replay_restoring") == 0
            and replay.metric("gspl_replay_restored_episodes") == 11
        ),
        30.0,
        "the restore",
    )
    after = status(cluster, keys)
    assert (after.stored_episodes, after.stored_steps) == (11, 88)
    # The run totals come back too: a restarted replay resumes the run's count.
    assert (after.env_steps, after.episodes) == (88, 11)
    assert after.goal_attempts == before.goal_attempts
    assert replay.metric("gspl_replay_episodes") == 11
    assert replay.metric("gspl_replay_run_env_steps") == 88
    # Restored episodes are recognised too: a resend racing the restart is not stored.
    assert insert(cluster, keys, sent[0]).status == "duplicate"
    # Restored steps only fill the minimum size, so inserting goes on at once.
    assert insert(cluster, keys, episode_message(rng, 12)) == InsertReply("stored", 96, 12, 0.0)


def test_learner_resumes_from_its_checkpoint_with_updates_and_version(cluster: Cluster):
    keys = Keys("resume")
    replay = cluster.start(["replay"], "resume", FAST_LEARNER)
    rng = np.random.default_rng(1)
    for i in range(7):  # 56 steps, 16 beyond learning_starts
        assert insert(cluster, keys, episode_message(rng, i)).status == "stored"
    learner = cluster.start(["learner"], "resume", FAST_LEARNER)
    wait_until(lambda: learner.metric("gspl_learner_updates_total") >= 5, 60.0, "5 updates")
    assert learner.stop() == 0
    assert replay.stop() == 0

    path = cluster.root / "resume" / "checkpoints" / "latest.pt"
    saved = torch.load(path, map_location="cpu", weights_only=True)
    updates, version = saved["learner"]["updates"], saved["extra"]["weights_version"]
    assert updates >= 5
    assert version == updates  # version 0 at start, then one publish per update
    assert saved["extra"]["config"]["model"]["width"] == 0.03

    # A replay that is never ready to sample keeps the resumed learner from updating, so
    # its state is exactly the checkpoint's.
    replay = cluster.start(["replay"], "resume", [*FAST_LEARNER, "learner.learning_starts=399"])
    learner = cluster.start(["learner"], "resume", FAST_LEARNER)
    ok, body = cluster.query_one(keys.weights_latest, attachment=NONCE)
    assert ok, body
    message = cluster.weights("resume", body)
    assert (message.version, message.updates) == (version + 1, updates)
    assert learner.metric("gspl_learner_updates_total") == updates
    assert learner.metric("gspl_learner_weights_version") == version + 1
    assert replay.stop() == 0

    # Replay comes back ready (restoring its episodes); fresh data grants sampling credit.
    cluster.start(["replay"], "resume", FAST_LEARNER)
    for i in range(10, 13):
        assert insert(cluster, keys, episode_message(rng, i)).status == "stored"
    wait_until(
        lambda: learner.metric("gspl_learner_updates_total") > updates, 60.0, "a resumed update"
    )

    def published_after_the_resume() -> bool:
        # the update counter moves before the update's weights are published
        ok, body = cluster.query_one(keys.weights_latest, attachment=NONCE)
        return ok and cluster.weights("resume", body).version > version + 1

    wait_until(published_after_the_resume, 60.0, "weights of a resumed update")


def bad_episode_message(rng: np.random.Generator) -> bytes:
    """A well-formed message whose episode names a structure outside the graph."""
    message = episode_message(rng, 0)
    message.episode.structures[1] = len(GRAPH) + 5
    return encode(message)


def test_malformed_input_is_counted_and_every_service_stays_up(cluster: Cluster):
    keys, fake = Keys("fuzz"), Keys("fake")
    sets = [*FAST_LEARNER, "cluster.max_message_bytes=1000000"]
    serve = cluster.start(["serve", "--roles", "replay,planner"], "fuzz", sets)
    rng = np.random.default_rng(2)
    noise = [rng.bytes(n) for n in (1, 17, 300, 5000)]
    not_a_message = msgpack.packb({"v": 1, "kind": "episode"})

    episodes = [
        *noise,
        b"",
        not_a_message,
        encode(SampleRequest(1, 2)),
        bad_episode_message(rng),
        rng.bytes(200_000),  # beyond the longest episode's bound, within max_message_bytes
    ]
    for payload in episodes:
        ok, body = cluster.ask_replay(keys, keys.episodes, InsertReply, payload)
        assert not ok, body
        refusal = decode(body, expect=Refusal)
        assert refusal.reason == "malformed" and refusal.detail.startswith("malformed episode")
        if len(payload) == 200_000:  # refused by its size alone, before it queues
            assert refusal.detail.startswith("malformed episode: 200000 bytes exceed"), refusal
    # Beyond max_message_bytes Zenoh drops a query as it arrives: replay never sees it.
    dropped = cluster.query(keys.episodes, rng.bytes(1_500_000), timeout=2.0)
    assert all(not ok for ok, _ in dropped), dropped
    for _, body in dropped:
        with pytest.raises(WireError):
            decode(body, expect=Refusal)
    samples = [*noise, encode(episode_message(rng, 0)), encode(SampleRequest(3, 5000))]
    for payload in samples:
        ok, body = cluster.ask_replay(keys, keys.sample, SampleBatch, payload)
        assert not ok, body
        assert decode(body, expect=Refusal).reason in ("malformed", "bad_request"), body
    # A query without a nonce has nothing to bind a signature to: refused, unsigned.
    unbound = (keys.episodes, keys.sample, keys.replay_status)
    for key in unbound:
        ok, body = cluster.query_one(key, encode(SampleRequest(4, 2)))
        assert not ok and "nonce" in decode(body, expect=Refusal).detail, body
    malformed = len(episodes) + len(samples) + len(unbound)
    wait_until(
        lambda: serve.metric("gspl_replay_malformed_messages_total") == malformed,
        10.0,
        "the replay malformed count",
    )
    assert status(cluster, keys).stored_episodes == 0
    assert insert(cluster, keys, episode_message(rng, 0)).status == "stored"

    plans = [
        *noise,
        b"[1]",
        b'{"start": ""}',
        b'{"start": "", "goal": 3}',
        b" " * 5000,
        b"[" * 3000,
    ]
    for payload in plans:
        ok, body = cluster.query_one(keys.plan, payload)
        assert ok and json.loads(body)["error"].startswith("malformed plan request")
    assert serve.metric("gspl_planner_malformed_messages_total") == len(plans)
    ok, body = cluster.query_one(keys.plan, json.dumps({"start": "", "goal": "c_c,_b_,_r_"}))
    assert ok and json.loads(body) == {"plan": ["c__", "c_c", "c_c,_b_", "c_c,_b_,_r_"]}
    ok, body = cluster.query_one(keys.plan, json.dumps({"start": "c__", "goal": "__c"}))
    assert ok and "cannot be reached" in json.loads(body)["error"]
    ok, body = cluster.query_one(keys.plan, json.dumps({"start": "x", "goal": "c__"}))
    assert ok and "unknown layer" in json.loads(body)["error"]
    assert serve.metric('gspl_planner_queries_total{outcome="plan"}') == 1
    assert serve.metric('gspl_planner_queries_total{outcome="error"}') == 2

    # A learner whose "replay" answers garbage, unsigned: a fake sample queryable run by the
    # test. The learner refuses every reply before parsing it.
    bad_batches = [
        rng.bytes(64),
        encode(SampleBatch(0, {"heightmap": np.zeros((2, 90, 90), np.uint8)})),
        encode(episode_message(rng, 0)),
    ]
    served = []

    def fake_replay(query: zenoh.Query) -> None:
        with query:
            query.reply(fake.sample, bad_batches[len(served) % len(bad_batches)])
            served.append(1)

    queryable = cluster.session.declare_queryable(fake.sample, fake_replay)
    try:
        learner = cluster.start(["learner"], "fake", sets)
        wait_until(
            lambda: (
                learner.metric(
                    'gspl_learner_replies_rejected_total{kind="sample",reason="unsigned"}'
                )
                >= 6
            ),
            30.0,
            "the learner to count unsigned batches",
        )
    finally:
        queryable.undeclare()
    for payload in noise:
        ok, body = cluster.query_one(fake.weights_latest, payload, attachment=NONCE)
        assert not ok and decode(body, expect=Refusal).detail.startswith("malformed weights query")
    for attachment in (None, b"short"):  # no nonce to sign into the reply
        ok, body = cluster.query_one(fake.weights_latest, attachment=attachment)
        assert not ok and "nonce" in decode(body, expect=Refusal).detail
    ok, body = cluster.query_one(fake.weights_latest, attachment=NONCE)
    assert ok and cluster.weights("fake", body).version == 0
    assert learner.metric("gspl_learner_updates_total") == 0
    assert serve.alive() and learner.alive()
    assert status(cluster, keys).stored_episodes == 1
    assert serve.stop() == 0 and learner.stop() == 0


def test_sampled_rewards_equal_the_rewards_of_the_stored_episodes(cluster: Cluster):
    """Through the replay process and the wire, as the learner receives them: every sampled
    transition is found in the episodes sent, and its reward, terminal flag and state-goal
    encoding are the ones recomputed from that episode (label: the subgoal pursued then)."""
    keys = Keys("rewards")
    cluster.start(["replay"], "rewards", [*FAST_LEARNER, "learner.batch_size=8"])
    rng = np.random.default_rng(5)
    sent = [episode_message(rng, i) for i in range(7)]
    for message in sent:
        assert insert(cluster, keys, message).status == "stored"
    index = {}
    for message in sent:
        e = message.episode
        for t in range(e.num_steps):
            key = (e.heightmaps[t].tobytes(), e.heightmaps[t + 1].tobytes(), tuple(e.actions[t]))
            index[key] = (e, t)
    positives = rows = 0
    for request_id in range(5):  # 3.2 samples per step x 16 steps beyond the start, + 8
        payload = encode(SampleRequest(request_id, 8))
        ok, body = cluster.ask_replay(keys, keys.sample, SampleBatch, payload)
        assert ok, body
        batch = batch_from_arrays(decode(body, expect=SampleBatch).arrays, GRAPH.state_size)
        for i in range(batch.reward.shape[0]):
            key = (
                batch.heightmap[i].tobytes(),
                batch.next_heightmap[i].tobytes(),
                tuple(int(a) for a in batch.action[i]),
            )
            episode, t = index[key]
            goal = int(episode.subgoals[t])
            hit = bool(episode.reached(episode.subgoals)[t])
            assert batch.reward[i] == float(hit) - 1.0 and batch.done[i] == hit
            state = AbstractState(int(episode.structures[t]), bool(episode.flags[t]))
            assert np.array_equal(batch.state_goal[i], GRAPH.encode_pair(state, goal))
            assert batch.holding[i] == episode.holding[t]
            positives += int(batch.done[i])
            rows += 1
    assert rows == 40 and 0 < positives < rows
