"""The replay service: the replay core (``services.replay.core``) behind Zenoh queryables.

Bindings (all under ``gspl/<run>/replay/``; ``Batch`` is ``common.batch.Batch``):

- ``episodes`` (queryable): an encoded EpisodeMessage in, an encoded InsertReply out
  (stored, duplicate, rate_limited, busy when the ingest queue is full, finished once the
  run's env-step budget is spent), or an error reply holding a Refusal ``malformed`` whose
  detail names the decoding or validation error (counted and dropped).
- ``sample`` (queryable): an encoded SampleRequest in, an encoded SampleBatch out (its
  arrays are the fields of ``Batch``), or an error reply holding a Refusal:
  ``not_ready``, ``rate_limited``, ``finished``, ``busy``, ``malformed``, ``bad_request``.
- ``status`` (queryable): an encoded RunStatus (run totals, fill, finished or not), or an
  error reply holding a Refusal ``busy`` when its queue is full.

Every query carries the asker's 16-byte nonce as its attachment, and every reply, error
replies included, is sealed with replay's private key for that nonce
(``common.signed_replies``); a query without a nonce is refused ``malformed`` unsigned
(counted, not queued).

Inserts, samples and status queries are handed from Zenoh's callback threads to one
worker per queue, so neither disk writes nor the core's lock ever stall the Zenoh runtime.
The status worker answers every query waiting with one RunStatus, taken under the core's
lock after they arrived, then pauses ``STATUS_REFRESH_S``: a flood of status queries
takes that lock at most once per pause (``gspl_replay_status_snapshots_total``). On start
the episodes in ``runs/<run>/replay/`` are restored in chunks by a background thread
(inserts are answered ``busy`` meanwhile, sampling goes on); a maintenance thread syncs
segments and the run totals every ``MAINTAIN_EVERY_S``.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Any

import zenoh

from common.batch import batch_to_arrays
from common.bus import Keys
from common.config import Config
from common.goal_graph import GoalGraph
from common.metrics import ReplayMetrics
from common.run_dir import RunDir
from common.run_secret import RunKeys
from common.signed_replies import ReplyKind, seal_reply
from common.signing import NONCE_BYTES
from common.wire import (
    EpisodeMessage,
    InsertReply,
    Refusal,
    RunStatus,
    SampleBatch,
    SampleRequest,
    WireError,
    decode,
    encode,
    episode_message_bytes,
)
from services.replay.core import LearnerProgress, Refused, ReplayCore

log = logging.getLogger(__name__)

MAX_SAMPLE_BATCH = 1024
"""Largest batch a SampleRequest may ask for."""
QUEUE_SIZE = 256
"""Queries waiting per queue before new ones are answered "busy"."""
SAMPLE_REQUEST_BYTES = 4096
"""Largest sample request accepted (an encoded SampleRequest takes under 100 bytes)."""
RESTORE_CHUNK = 32
"""Episodes restored per hold of the store lock."""
MAINTAIN_EVERY_S = 2.0
"""Period of the segment and totals sync."""
BUSY_RETRY_S = 0.5
STATUS_REFRESH_S = 0.01
"""Least time between two status snapshots (what queues meanwhile shares the next one)."""


def _nonce(query: zenoh.Query) -> bytes | None:
    """The nonce a query carries, or None without one of ``NONCE_BYTES``."""
    nonce = b"" if query.attachment is None else query.attachment.to_bytes()
    return nonce if len(nonce) == NONCE_BYTES else None


class ReplayService:
    """A replay core with its Zenoh queryables and worker threads."""

    def __init__(
        self, cfg: Config, run: RunDir, graph: GoalGraph, metrics: ReplayMetrics, *, key: RunKeys
    ) -> None:
        if key.run != run.name:
            raise ValueError(f"the key is run {key.run!r}'s, not {run.name!r}'s")
        self.signer = key.signer("replay")
        self.cfg, self.run_dir, self.metrics = cfg, run, metrics
        self.keys = Keys(run.name)
        self.core = ReplayCore(cfg, graph, run.replay)
        self.payload_bytes = {
            "episodes": min(
                cfg.cluster.max_message_bytes, episode_message_bytes(self.core.longest)
            ),
            "sample": SAMPLE_REQUEST_BYTES,
        }
        """Largest payload each queue takes: larger ones are refused before they queue."""
        if self.core.totals_note:
            log.warning("%s", self.core.totals_note)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._queues: dict[str, queue.Queue[zenoh.Query | None]] = {}
        self._declared: list[Any] = []
        self.metrics.restoring.set(int(self.core.restoring))
        self._update_gauges()
        self._goal_gauges()

    # -- transport-free operations -------------------------------------------------------------
    def insert(self, message: EpisodeMessage) -> InsertReply:
        """The core's insert, counted in the metrics."""
        reply = self.core.insert(message)
        if reply.status == "stored":
            self.metrics.inserts.inc()
            self.metrics.inserted_steps.inc(message.episode.num_steps)
            self._goal_gauges()
        elif reply.status == "duplicate":
            self.metrics.duplicates.inc()
        elif reply.status == "rate_limited":
            self.metrics.rate_limited.labels(side="insert").inc()
        self._update_gauges()
        return reply

    def sample(self, request: SampleRequest) -> SampleBatch:
        """One batch for a request; raises Refused with the protocol's reason."""
        n = request.batch_size
        if n > MAX_SAMPLE_BATCH:
            detail = f"batch_size {n} exceeds {MAX_SAMPLE_BATCH}"
            raise Refused("bad_request", detail, malformed=True)
        try:
            learner = (
                LearnerProgress(request.learner_incarnation, request.learner_updates)
                if request.learner_incarnation
                else None
            )
            batch = self.core.sample(n, learner)
        except Refused as e:
            if e.reason == "rate_limited":
                self.metrics.rate_limited.labels(side="sample").inc()
            raise
        self.metrics.samples.inc(n)
        self._update_gauges()
        return SampleBatch(request.request_id, batch_to_arrays(batch))

    def _goal_gauges(self) -> None:
        totals = self.core.totals
        for kind, attempts, successes in (
            ("end_goal", totals.goal_attempts, totals.goal_successes),
            ("subgoal", totals.subgoal_attempts, totals.subgoal_successes),
        ):
            for goal, count in attempts.items():
                self.metrics.run_goal_attempts.labels(goal=goal, kind=kind).set(count)
                self.metrics.run_goal_successes.labels(goal=goal, kind=kind).set(
                    successes.get(goal, 0)
                )

    def _update_gauges(self) -> None:
        core = self.core
        self.metrics.episodes.set(len(core.store))
        self.metrics.steps.set(core.store.num_steps)
        self.metrics.samples_per_insert.set(core.limiter.samples_per_insert())
        self.metrics.run_env_steps.set(core.totals.env_steps)
        self.metrics.run_episodes.set(core.totals.episodes)
        success, progress = core.totals.mean_success(), core.totals.mean_progress()
        if success is not None and progress is not None:
            self.metrics.recent_success.set(success)
            self.metrics.recent_progress.set(progress)

    # -- restore and maintenance ---------------------------------------------------------------
    def _restore(self) -> None:
        try:
            while not self._stop.is_set() and self.core.restore_step(RESTORE_CHUNK):
                self.metrics.restored_episodes.set(self.core.restored)
                self._update_gauges()
        except Exception:  # an unreadable segment must not leave replay "restoring" for good
            log.exception("restore stopped early; serving what was restored")
            self.core.abandon_restore()
        self.metrics.restored_episodes.set(self.core.restored)
        self.metrics.restoring.set(0)
        self._update_gauges()
        self._goal_gauges()

    def _maintain(self) -> None:
        while not self._stop.wait(MAINTAIN_EVERY_S):
            self.core.sync()

    # -- Zenoh bindings ------------------------------------------------------------------------
    def start(self, session: zenoh.Session) -> None:
        """Declare the queryables and the liveliness token; start the worker threads."""
        self._spawn(self._restore, "replay-restore")
        self._spawn(self._maintain, "replay-maintain")
        for name, what, key, handler in (
            ("episodes", "episode", self.keys.episodes, self._handle_insert),
            ("sample", "sample request", self.keys.sample, self._handle_sample),
        ):
            q: queue.Queue[zenoh.Query | None] = queue.Queue(QUEUE_SIZE)
            self._queues[name] = q
            self._spawn(lambda q=q, h=handler: self._work(q, h), f"replay-{name}")
            enqueue = self._enqueuer(q, key, what, self.payload_bytes[name])
            self._declared.append(session.declare_queryable(key, enqueue))
        self._queues["status"] = queue.Queue(QUEUE_SIZE)
        self._spawn(self._answer_status, "replay-status")
        self._declared.append(session.declare_queryable(self.keys.replay_status, self._on_status))
        self._declared.append(session.liveliness().declare_token(self.keys.alive("replay", 0)))

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def _enqueuer(
        self, q: queue.Queue[zenoh.Query | None], key: str, what: str, max_bytes: int
    ) -> Callable:
        def on_query(query: zenoh.Query) -> None:
            if not self._has_nonce(query, what):
                return
            size = 0 if query.payload is None else len(query.payload)
            if size > max_bytes:  # refused before it queues: the queue holds no large payload
                self.metrics.malformed.inc()
                with query:
                    detail = f"malformed {what}: {size} bytes exceed {max_bytes}"
                    self._refuse(query, Refusal.of("malformed", detail))
                return
            try:
                q.put_nowait(query)
            except queue.Full:
                with query:
                    if key == self.keys.episodes:
                        totals = self.core.totals
                        busy = InsertReply("busy", totals.env_steps, totals.episodes, BUSY_RETRY_S)
                        self._answer(query, key, busy)
                    else:
                        self._refuse(query, Refusal.of("busy"))

        return on_query

    def _work(
        self, q: queue.Queue[zenoh.Query | None], handle: Callable[[zenoh.Query], None]
    ) -> None:
        while (query := q.get()) is not None:
            with query:
                try:
                    handle(query)
                except Exception as e:  # a failed write must not end the service
                    log.exception("answering a query failed")
                    self._refuse(query, Refusal.of("internal", f"{type(e).__name__}: {e}"))

    def _has_nonce(self, query: zenoh.Query, what: str) -> bool:
        """True for a query with a nonce; one without is refused (unsigned) and counted."""
        if _nonce(query) is not None:
            return True
        self.metrics.malformed.inc()
        with query:
            detail = f"malformed {what}: no {NONCE_BYTES}-byte nonce attached"
            query.reply_err(encode(Refusal.of("malformed", detail)))
        return False

    def _sealed(self, query: zenoh.Query, kind: ReplyKind, body: bytes) -> bytes:
        """``body``, an encoded ``kind``, sealed for the query's nonce."""
        nonce = _nonce(query)
        assert nonce is not None  # checked before the query queued
        return seal_reply(self.signer, nonce, kind, body)

    def _answer(self, query: zenoh.Query, key: str, message: InsertReply | SampleBatch) -> None:
        """Reply ``message``, sealed for the query's nonce."""
        query.reply(key, self._sealed(query, type(message), encode(message)))

    def _refuse(self, query: zenoh.Query, refusal: Refusal) -> None:
        """Error-reply ``refusal``, sealed for the query's nonce."""
        query.reply_err(self._sealed(query, Refusal, encode(refusal)))

    def _payload(self, query: zenoh.Query) -> bytes:
        payload = query.payload
        return b"" if payload is None else payload.to_bytes()

    def _handle_insert(self, query: zenoh.Query) -> None:
        try:
            limit = self.payload_bytes["episodes"]
            message = decode(self._payload(query), limit, expect=EpisodeMessage)
            reply = self.insert(message)
        except (WireError, ValueError) as e:
            self.metrics.malformed.inc()
            self._refuse(query, Refusal.of("malformed", f"malformed episode: {e}"))
            return
        self._answer(query, self.keys.episodes, reply)

    def _handle_sample(self, query: zenoh.Query) -> None:
        try:
            limit = self.payload_bytes["sample"]
            request = decode(self._payload(query), limit, expect=SampleRequest)
            batch = self.sample(request)
        except WireError as e:
            self.metrics.malformed.inc()
            self._refuse(query, Refusal.of("malformed", f"malformed sample request: {e}"))
            return
        except Refused as e:
            if e.malformed:
                self.metrics.malformed.inc()
            self._refuse(query, Refusal.of(e.reason, e.detail))
            return
        self._answer(query, self.keys.sample, batch)

    def _on_status(self, query: zenoh.Query) -> None:
        if not self._has_nonce(query, "status query"):
            return
        try:
            self._queues["status"].put_nowait(query)
        except queue.Full:
            self.metrics.status_queries.labels(outcome="busy").inc()
            with query:
                self._refuse(query, Refusal.of("busy"))

    def _answer_status(self) -> None:
        q, key = self._queues["status"], self.keys.replay_status
        while (first := q.get()) is not None:
            waiting = [first]
            while waiting[-1] is not None and not q.empty():
                waiting.append(q.get_nowait())
            queries = [w for w in waiting if w is not None]
            try:
                body = encode(self.core.status())
                self.metrics.status_snapshots.inc()
                for query in queries:
                    with query:
                        query.reply(key, self._sealed(query, RunStatus, body))
                self.metrics.status_queries.labels(outcome="answered").inc(len(queries))
            except Exception:  # a failed reply must not end status answers
                log.exception("answering status queries failed")
            if waiting[-1] is None:
                return
            self._stop.wait(STATUS_REFRESH_S)

    def close(self) -> None:
        """Undeclare everything, stop the threads and close the open segment."""
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
        self._stop.set()
        for q in self._queues.values():
            while True:
                try:
                    pending = q.get_nowait()
                except queue.Empty:
                    break
                if pending is not None:
                    pending.drop()
            q.put(None)
        for thread in self._threads:
            thread.join()
        self.core.close()
