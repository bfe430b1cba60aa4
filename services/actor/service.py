"""The actor process: Algorithm 1 in PyBullet, weights from the learner, episodes to replay.

Start-up: metrics server, Zenoh session (opened here, in the process that uses it, after any
fork), liveliness token ``keys.alive("actor", id)``, the simulators, a subscriber on
``keys.weights``; then it queries ``keys.weights_latest`` until the learner answers and acts
only once it has weights. Weights from either source pass the same checks
(``weights_inbox``: sealed with the learner's private key, of the learner incarnation a
fresh reply confirmed, newer than any accepted, fitting the network, finite); each rejection
counts in gspl_actor_weights_rejected_total by reason. Every ``weights_latest`` query
carries a new nonce as its attachment, which the learner signs into its reply: the first
reply, and the one after a broadcast of an unconfirmed incarnation (a learner restart),
tell the actor which incarnation is current, so a recorded broadcast of an earlier one is
refused. With ``cluster.inference = "central"`` there is no network, no subscriber and no
weights query: each action's network part is asked of the inference role in the learner's
process (``inference_client``: replies sealed with the learner's key for each request's
nonce; no answer is retried with a backoff, so the actor waits out a missing or restarting
learner), and its episodes record the weights version the role answered with. Acting:
``ActorLoop`` (the same loop ``gspl bench cluster`` runs without transport) with one torch
thread; newer weights are swapped in between actions; each finished episode goes through the
insert protocol (``outbox``), at most one per simulator unconfirmed, the loop waiting while
the buffer is full; every insert reply carries the run's env steps, which set the actor's
epsilon. Insert and status queries carry a fresh nonce, and only replies sealed with
replay's key for it (``signed_replies``) are read: any other is counted in
gspl_actor_replies_rejected_total by kind and reason and taken for no reply. Once replay
answers ``finished`` (the run's budget is spent) the actor stops acting and idles until
told to stop. A StatsMessage goes on ``keys.stats(id)`` every
``STATS_EVERY_S``. Stopping (the stop event, set by SIGTERM/SIGINT in the CLI) gives the
sender ``DRAIN_S`` to empty the buffer, then closes the session and the simulators. Seeds
and the epsilon rule: ``actor_loop``.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import Counter

import torch
import zenoh
from prometheus_client import CollectorRegistry

from common.bus import Keys, open_session
from common.config import Config
from common.logs import announce
from common.metrics import ActorMetrics, start_metrics_server
from common.run_secret import RunKeys
from common.signed_replies import ReplyKind, ReplyRejected, new_nonce, open_reply
from common.wire import (
    InsertReply,
    Refusal,
    RunStatus,
    StatsMessage,
    WireError,
    decode,
    encode,
    weights_message_bytes,
)
from services.actor.ack_log import AckLog, with_ack_log
from services.actor.actor_loop import ActorLoop, Finished
from services.actor.inference_client import CentralActions, Stopped
from services.actor.outbox import (
    MAX_REPLY_BYTES,
    InsertResult,
    InsertSender,
    Outbox,
    parse_insert_error,
    parse_insert_reply,
)
from services.actor.weights_inbox import WeightsInbox

STATS_EVERY_S = 2.0
MAX_STATUS_BYTES = 1 << 20
"""Largest replay status reply accepted."""
WEIGHTS_QUERY_TIMEOUT_S = 2.0
WEIGHTS_RETRY_S = 0.5
INSERT_TIMEOUT_S = 5.0
DRAIN_S = 3.0
MALFORMED_LOGGED = 5
"""Malformed messages (and rejected weights) logged one by one; after that every hundredth."""

log = logging.getLogger(__name__)


class ActorService:
    """One actor of a run; ``run`` blocks until ``stop`` is set."""

    def __init__(
        self,
        cfg: Config,
        actor_id: int,
        key: RunKeys,
        metrics_port: int | None = None,
        acks: AckLog | None = None,
    ) -> None:
        """``key``: the run's public keys (an actor holds no private key); ``acks``: where
        acknowledged episodes are logged (``cluster.ack_log``)."""
        if actor_id < 0:
            raise ValueError(f"actor id must be >= 0, got {actor_id}")
        if key.run != cfg.run.name:
            raise ValueError(f"the key is run {key.run!r}'s, not {cfg.run.name!r}'s")
        self.cfg, self.actor_id, self.key, self.acks = cfg, actor_id, key, acks
        self.metrics_port = cfg.cluster.metrics_port if metrics_port is None else metrics_port
        self.keys = Keys(cfg.run.name)
        self.registry = CollectorRegistry()
        self.metrics = ActorMetrics(self.registry)
        self.outbox = Outbox(cfg.env.num_envs)
        self.goal_attempts: Counter[str] = Counter()
        self.goal_successes: Counter[str] = Counter()
        self.malformed_count = 0
        self.rejected_count = 0
        self.replies_rejected_count = 0
        self.metrics.policy_version.set(-1)  # no weights yet

    def run(self, stop: threading.Event) -> None:
        """Serve until ``stop`` is set, then shut down cleanly."""
        torch.set_num_threads(1)
        _, url = start_metrics_server(self.metrics_port, self.registry)
        session = open_session(self.cfg.cluster, {"actor"})
        try:
            central = None
            if self.cfg.cluster.inference == "central":
                verifier = self.key.learner_public
                central = CentralActions(session, self.keys, verifier, self.metrics, stop)
            loop = ActorLoop(self.cfg, self.actor_id, actions=central)
            try:
                self._serve(session, loop, url, stop)
            finally:
                loop.close()
        finally:
            session.close()

    def _serve(
        self, session: zenoh.Session, loop: ActorLoop, url: str, stop: threading.Event
    ) -> None:
        keys, cluster = self.keys, self.cfg.cluster
        token = session.liveliness().declare_token(keys.alive("actor", self.actor_id))
        inbox, subscriber = None, None
        if loop.network is not None:
            shapes = {n: tuple(t.shape) for n, t in loop.network.model.state_dict().items()}
            max_bytes = min(cluster.max_message_bytes, weights_message_bytes(shapes))
            inbox = WeightsInbox(shapes, max_bytes, self.key.learner_public, self._rejected)
            subscriber = session.declare_subscriber(
                keys.weights, lambda sample: inbox.offer(sample.payload.to_bytes())
            )
        endpoint = cluster.zenoh_router or cluster.zenoh_listen
        announce(
            "gspl actor ready: role=actor id=%d pid=%d metrics=%s zenoh=%s",
            self.actor_id, os.getpid(), url, endpoint,
        )  # fmt: skip
        send = with_ack_log(self.acks, lambda p: self._insert(session, p))
        sender = InsertSender(self.outbox, send, lambda r: self._on_insert(loop, r))
        try:
            if inbox is None or self._await_weights(session, inbox, loop, stop):
                self._await_run_steps(session, loop, stop)
                log.info(
                    "acting with %s at run step %d (epsilon %.3f)",
                    "the inference role" if inbox is None else f"weights version {loop.version}",
                    loop.run_steps(),
                    loop.epsilon(),
                )
                sender.start()
                self._act(session, loop, inbox, stop, sender.finished)
                if not self.outbox.wait_empty(DRAIN_S):
                    log.warning("%d episodes unconfirmed", len(self.outbox))
        finally:
            if sender.is_alive():
                sender.stop()
            if subscriber is not None:
                subscriber.undeclare()
            token.undeclare()

    # -- weights ------------------------------------------------------------------------------
    def _await_weights(
        self, session: zenoh.Session, inbox: WeightsInbox, loop: ActorLoop, stop: threading.Event
    ) -> bool:
        """Query the latest weights until some arrive (or ``stop``); True once applied."""
        while not stop.is_set():
            replies = session.get(
                self.keys.weights_latest,
                attachment=inbox.ask(),
                timeout=WEIGHTS_QUERY_TIMEOUT_S,
            )
            for reply in replies:
                self._on_weights_reply(inbox, reply)
            if self._apply(inbox, loop):
                return True
            stop.wait(WEIGHTS_RETRY_S)
        return False

    def _on_weights_reply(self, inbox: WeightsInbox, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            inbox.offer(reply.ok.payload.to_bytes())
        else:
            self._malformed(f"weights query refused: {reply.err.payload.to_bytes()[:200]!r}")

    def _confirm_incarnation(self, session: zenoh.Session, inbox: WeightsInbox) -> None:
        """Ask for the latest weights without waiting: the reply, in a Zenoh thread, tells
        the inbox the learner's current incarnation."""
        session.get(
            self.keys.weights_latest,
            lambda reply: self._on_weights_reply(inbox, reply),
            attachment=inbox.ask(),
            timeout=WEIGHTS_QUERY_TIMEOUT_S,
        )

    def _await_run_steps(
        self, session: zenoh.Session, loop: ActorLoop, stop: threading.Event
    ) -> None:
        """Take the run's env steps from replay's status before the first action, so a
        late or restarted actor starts at the run's epsilon (inserts keep it current)."""
        while not stop.is_set():
            nonce = new_nonce()
            replies = session.get(
                self.keys.replay_status, attachment=nonce, timeout=WEIGHTS_QUERY_TIMEOUT_S
            )
            for reply in replies:
                if reply.ok is None:  # a refusal (busy): counted if forged, else skipped
                    self._open("status", nonce, Refusal, reply.err.payload.to_bytes())
                    continue
                body = self._open("status", nonce, RunStatus, reply.ok.payload.to_bytes())
                if body is None:
                    continue
                try:
                    status = decode(body, MAX_STATUS_BYTES, RunStatus)
                except WireError as exc:
                    self._malformed(str(exc))
                    continue
                loop.observe_run_steps(status.env_steps)
                return
            stop.wait(WEIGHTS_RETRY_S)

    def _apply(self, inbox: WeightsInbox | None, loop: ActorLoop) -> bool:
        """Take the pending weights, if any (True then), and set the policy gauges; with
        central inference there are none, and the role acts with the newest published."""
        msg = None if inbox is None else inbox.take()
        if msg is not None:
            loop.load(msg)
        self.metrics.policy_version.set(loop.version)
        newest = loop.version if inbox is None else inbox.newest_version
        self.metrics.policy_lag.set(max(newest - loop.version, 0))
        return msg is not None

    def _open(
        self, kind: str, nonce: bytes, reply_kind: ReplyKind, payload: bytes
    ) -> memoryview | None:
        """The body of a reply replay sealed for ``nonce``; None, counted, for any other."""
        max_bytes = MAX_STATUS_BYTES if reply_kind is RunStatus else MAX_REPLY_BYTES
        try:
            return open_reply(self.key.replay_public, nonce, reply_kind, payload, max_bytes)
        except ReplyRejected as e:
            self.metrics.replies_rejected.labels(kind=kind, reason=e.reason).inc()
            self.replies_rejected_count += 1
            n = self.replies_rejected_count
            if n <= MALFORMED_LOGGED or n % 100 == 0:
                log.warning("rejected replay reply #%d (%s): %s", n, e.reason, e)
            return None

    def _malformed(self, reason: str) -> None:
        self.metrics.malformed.inc()
        self.malformed_count += 1
        if self.malformed_count <= MALFORMED_LOGGED or self.malformed_count % 100 == 0:
            log.warning("malformed message #%d: %s", self.malformed_count, reason)

    def _rejected(self, reason: str, detail: str) -> None:
        """Count weights the inbox dropped; undecodable ones are also malformed messages."""
        self.metrics.weights_rejected.labels(reason=reason).inc()
        if reason == "malformed":
            self._malformed(detail)
            return
        self.rejected_count += 1
        if self.rejected_count <= MALFORMED_LOGGED or self.rejected_count % 100 == 0:
            log.warning("rejected weights #%d (%s): %s", self.rejected_count, reason, detail)

    # -- acting -------------------------------------------------------------------------------
    def _act(
        self,
        session: zenoh.Session,
        loop: ActorLoop,
        inbox: WeightsInbox | None,
        stop: threading.Event,
        budget_spent: threading.Event,
    ) -> None:
        last_stats, last_steps = time.monotonic(), loop.env_steps
        last_ask = 0.0
        while not stop.is_set():
            if budget_spent.is_set():
                log.info("the run's env-step budget is spent; idle")
                stop.wait()
                break
            due = time.monotonic() - last_ask >= WEIGHTS_RETRY_S
            if inbox is not None and inbox.wants_confirmation and due:
                self._confirm_incarnation(session, inbox)
                last_ask = time.monotonic()
            self._apply(inbox, loop)
            try:
                steps, finished = loop.step()
            except Stopped:  # told to stop while waiting for the inference role
                break
            self.metrics.env_steps.inc(steps)
            for item in finished:
                self._record(loop, item)
                if not self.outbox.put(encode(item.message), stop):
                    break
            self.metrics.buffered_episodes.set(len(self.outbox))
            now = time.monotonic()
            if now - last_stats >= STATS_EVERY_S:
                rate = (loop.env_steps - last_steps) / (now - last_stats)
                self.metrics.env_steps_per_s.set(rate)
                session.put(self.keys.stats(self.actor_id), encode(self._stats(loop, rate)))
                last_stats, last_steps = now, loop.env_steps

    def _record(self, loop: ActorLoop, item: Finished) -> None:
        name = loop.graph.name
        outcome = item.outcome
        self.metrics.episodes.inc()
        for subgoal, reached in outcome.subgoal_results:
            self.metrics.goal_attempt(name(subgoal), "subgoal", reached)
        end = name(outcome.episode.end_goal)
        self.metrics.goal_attempt(end, "end_goal", outcome.success)
        self.goal_attempts[end] += 1
        self.goal_successes[end] += int(outcome.success)

    def _stats(self, loop: ActorLoop, rate: float) -> StatsMessage:
        return StatsMessage(
            actor_id=self.actor_id,
            policy_version=max(loop.version, 0),
            env_steps=loop.env_steps,
            episodes=loop.episodes,
            steps_per_s=rate,
            wall_time=time.time(),
            goal_attempts=dict(self.goal_attempts),
            goal_successes=dict(self.goal_successes),
        )

    # -- inserting ----------------------------------------------------------------------------
    def _insert(self, session: zenoh.Session, payload: bytes) -> InsertResult:
        nonce = new_nonce()
        replies = session.get(
            self.keys.episodes, payload=payload, attachment=nonce, timeout=INSERT_TIMEOUT_S
        )
        for reply in replies:
            ok = reply.ok is not None
            sample = reply.ok if ok else reply.err
            body = self._open(
                "insert", nonce, InsertReply if ok else Refusal, sample.payload.to_bytes()
            )
            if body is not None:
                return parse_insert_reply(body) if ok else parse_insert_error(body)
        return InsertResult("unanswered")

    def _on_insert(self, loop: ActorLoop, result: InsertResult) -> None:
        if result.run_env_steps >= 0:
            loop.observe_run_steps(result.run_env_steps)
        if result.status == "stored":
            self.metrics.confirmed.inc()
        elif result.status == "bad_reply":
            self._malformed(result.detail)
        elif result.status in ("rejected", "unanswered") and result.detail:
            log.warning("insert %s: %s", result.status, result.detail)
        self.metrics.buffered_episodes.set(len(self.outbox))
