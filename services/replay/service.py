"""The replay service: confirmed episode inserts, batch sampling, persistence, status.

Zenoh bindings (all under ``gspl/<run>/replay/``):

- ``episodes`` (queryable): an encoded EpisodeMessage in; the reply is JSON
  ``{"ok": true, "episodes": <stored>, "inserts": <total>}`` once the episode is stored
  and appended to its segment file, ``{"ok": false, "reason": "rate_limited",
  "retry_after_s": <float>}`` when the samples-per-insert limiter holds the actors back
  (nothing stored), ``{"ok": true, "duplicate": true, ...}`` for an episode already
  stored (a resend after a lost confirmation; it is not stored twice),
  ``{"ok": false, "reason": "busy", ...}`` when the ingest queue is full, or a reply_err
  with the decoding or validation error (counted as malformed).
- ``sample`` (queryable): an encoded SampleRequest in, an encoded SampleBatch out (its
  arrays are the fields of ``services.replay.store.Batch``), or a reply_err "not_ready"
  (fewer than learning_starts steps stored), "rate_limited" or "busy".
- ``status`` (queryable): JSON with episodes, steps, inserts, samples, spi, restoring.

Queries are handed from Zenoh's callback threads to one worker per queue, so slow disk
writes never stall the Zenoh runtime. On start the episodes in ``runs/<run>/replay/`` are
restored in chunks by a background thread while new inserts are already served; restored
steps fill the limiter's minimum size but grant no sampling credit (see rate_limiter).
Restored episodes enter the store after any that arrive during the restore, so eviction
then treats them as the newer ones.
"""

from __future__ import annotations

import json
import queue
import sys
import threading
import time
import traceback
from collections.abc import Callable, Iterator
from typing import Any

import zenoh

from common.bus import Keys
from common.config import Config
from common.episode import max_episode_steps
from common.goal_graph import GoalGraph
from common.metrics import ReplayMetrics
from common.wire import EpisodeMessage, SampleBatch, SampleRequest, WireError, decode, encode
from services.learner.run_dir import RunDir
from services.replay.batch_codec import batch_to_arrays
from services.replay.dedup import RecentEpisodes, episode_digest, payload_digest
from services.replay.rate_limiter import SampleToInsertRatio
from services.replay.segments import ReadStats, SegmentWriter, read_segments
from services.replay.store import ReplayStore

MAX_SAMPLE_BATCH = 1024
"""Largest batch a SampleRequest may ask for."""
QUEUE_SIZE = 256
"""Queries waiting per queue before new ones are answered "busy"."""
RESTORE_CHUNK = 32
"""Episodes restored per hold of the store lock."""
MAINTAIN_EVERY_S = 2.0
"""Period of the segment sync/prune and the sample-rate estimate."""
DEDUP_WINDOW = 65_536
"""Most recent stored episodes whose resends are recognised."""


class Refused(Exception):
    """A request answered with a reason instead of data ("not_ready", "rate_limited", ...)."""

    def __init__(self, reason: str, malformed: bool = False) -> None:
        super().__init__(reason)
        self.reason = reason
        self.malformed = malformed


def insert_slack_steps(cfg: Config) -> int:
    """Steps actors may run ahead of the ratio: two of the longest episodes per actor."""
    longest = max_episode_steps(cfg.policy.subgoal_max_steps, cfg.run.max_height)
    return 2 * longest * cfg.cluster.actors


class ReplayService:
    """Store, limiter and segment files of one run, with their Zenoh queryables."""

    def __init__(self, cfg: Config, run: RunDir, graph: GoalGraph, metrics: ReplayMetrics) -> None:
        self.cfg, self.run_dir, self.metrics = cfg, run, metrics
        self.keys = Keys(run.name)
        self.max_bytes = cfg.cluster.max_message_bytes
        self.store = ReplayStore(
            cfg.replay.capacity_episodes, graph, cfg.run.method, seed=cfg.run.seed
        )
        self.limiter = SampleToInsertRatio(
            spi=cfg.replay.samples_per_insert,
            min_size=cfg.learner.learning_starts,
            tolerance=cfg.replay.spi_tolerance,
            sample_slack=cfg.learner.batch_size,
            insert_slack=insert_slack_steps(cfg),
        )
        self.lock = threading.Lock()
        self.inserts = 0
        self.recent = RecentEpisodes(DEDUP_WINDOW)
        self.restore_stats = ReadStats()
        self.restored = 0
        # The restore generator lists the segment files on its first step: take that step
        # before the writer opens its new file, so only the files of earlier runs are read.
        self._restore_iter = read_segments(run.replay, self.max_bytes, self.restore_stats)
        self._restore_first = next(self._restore_iter, None)
        self.restoring = self._restore_first is not None
        self.segments = SegmentWriter(run.replay)
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._queues: dict[str, queue.Queue[zenoh.Query | None]] = {}
        self._declared: list[Any] = []
        self._sample_rate = 0.0  # sampled transitions per second, recent
        self.metrics.restoring.set(int(self.restoring))

    # -- transport-free operations -------------------------------------------------------------
    def insert(self, message: EpisodeMessage) -> dict[str, Any]:
        """Store one episode per the insert protocol; returns the JSON reply document.
        Raises ValueError naming what is wrong with an episode the store refuses."""
        payload = encode(message)  # one encoding for the digest and the segment record
        digest = payload_digest(payload)
        with self.lock:
            if digest in self.recent:
                self.metrics.duplicates.inc()
                return {
                    "ok": True,
                    "duplicate": True,
                    "episodes": len(self.store),
                    "inserts": self.inserts,
                }
            if not self.limiter.can_insert():
                self.metrics.rate_limited.labels(side="insert").inc()
                return {"ok": False, "reason": "rate_limited", "retry_after_s": self._retry_after()}
            self.store.add(message.episode)
            self.segments.append_encoded(payload)
            self.recent.remember(digest)
            steps = message.episode.num_steps
            self.limiter.insert(steps)
            self.inserts += 1
            reply = {"ok": True, "episodes": len(self.store), "inserts": self.inserts}
            self._update_gauges()
        self.metrics.inserts.inc()
        self.metrics.inserted_steps.inc(steps)
        return reply

    def sample(self, request: SampleRequest) -> SampleBatch:
        """One batch for a request; raises Refused with the protocol's reason."""
        n = request.batch_size
        if n > MAX_SAMPLE_BATCH:
            raise Refused(f"bad_request: batch_size {n} exceeds {MAX_SAMPLE_BATCH}", True)
        with self.lock:
            if not self.store.can_sample(self.cfg.learner.learning_starts):
                raise Refused("not_ready")
            if not self.limiter.can_sample(n):
                self.metrics.rate_limited.labels(side="sample").inc()
                raise Refused("rate_limited")
            batch = self.store.sample(n)
            self.limiter.sample(n)
            self._update_gauges()
        self.metrics.samples.inc(n)
        return SampleBatch(request.request_id, batch_to_arrays(batch))

    def status(self) -> dict[str, Any]:
        """Fill and limiter state, as the status queryable reports it."""
        with self.lock:
            state = self.limiter.state()
            return {
                "episodes": len(self.store),
                "steps": self.store.num_steps,
                "inserts": self.inserts,
                "inserted_steps": state.inserted,
                "samples": state.sampled,
                "spi": state.samples_per_insert,
                "spi_target": self.limiter.spi,
                "can_insert": self.limiter.can_insert(),
                "can_sample": self.store.can_sample(self.cfg.learner.learning_starts)
                and self.limiter.can_sample(self.cfg.learner.batch_size),
                "restoring": self.restoring,
                "restored_episodes": self.restored,
                "restore_corrupt_records": self.restore_stats.corrupt,
            }

    def _update_gauges(self) -> None:
        self.metrics.episodes.set(len(self.store))
        self.metrics.steps.set(self.store.num_steps)
        self.metrics.samples_per_insert.set(self.limiter.samples_per_insert())

    def _retry_after(self) -> float:
        """Seconds until the learner has likely sampled enough for inserts to resume."""
        lim = self.limiter
        low = lim.spi * lim.beyond_min * (1 - lim.tolerance) - lim.spi * lim.insert_slack
        deficit = max(1.0, low - lim.sampled)
        if self._sample_rate <= 0:
            return 1.0
        return round(min(2.0, max(0.05, deficit / self._sample_rate)), 3)

    # -- restore and maintenance ---------------------------------------------------------------
    def _restore(self) -> None:
        messages: Iterator[EpisodeMessage] = self._restore_iter
        pending = [self._restore_first] if self._restore_first is not None else []
        self._restore_first = None
        done = False
        while not done and not self._stop.is_set():
            while len(pending) < RESTORE_CHUNK:
                message = next(messages, None)
                if message is None:
                    done = True
                    break
                pending.append(message)
            with self.lock:
                for message in pending:
                    try:
                        self.store.add(message.episode)
                    except ValueError:
                        self.restore_stats.corrupt += 1
                        continue
                    self.recent.remember(episode_digest(message))
                    self.limiter.fill(message.episode.num_steps)
                    self.restored += 1
                self._update_gauges()
            self.metrics.restored_episodes.set(self.restored)
            pending = []
        with self.lock:
            self.restoring = False
        self.metrics.restoring.set(0)

    def _maintain(self) -> None:
        last_sampled, last_time = self.limiter.sampled, time.monotonic()
        while not self._stop.wait(MAINTAIN_EVERY_S):
            with self.lock:
                self.segments.sync()
                self.segments.prune(self.cfg.replay.capacity_episodes)
                now, sampled = time.monotonic(), self.limiter.sampled
                self._sample_rate = (sampled - last_sampled) / max(now - last_time, 1e-9)
                last_sampled, last_time = sampled, now

    # -- Zenoh bindings ------------------------------------------------------------------------
    def start(self, session: zenoh.Session) -> None:
        """Declare the queryables and the liveliness token; start the worker threads."""
        self._spawn(self._restore, "replay-restore")
        self._spawn(self._maintain, "replay-maintain")
        for name, key, handler in (
            ("episodes", self.keys.episodes, self._handle_insert),
            ("sample", self.keys.sample, self._handle_sample),
        ):
            q: queue.Queue[zenoh.Query | None] = queue.Queue(QUEUE_SIZE)
            self._queues[name] = q
            self._spawn(lambda q=q, h=handler: self._work(q, h), f"replay-{name}")
            self._declared.append(session.declare_queryable(key, self._enqueuer(q, key)))
        self._declared.append(session.declare_queryable(self.keys.replay_status, self._on_status))
        self._declared.append(session.liveliness().declare_token(self.keys.alive("replay", 0)))

    def _spawn(self, target: Callable[[], None], name: str) -> None:
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def _enqueuer(self, q: queue.Queue[zenoh.Query | None], key: str) -> Callable:
        def on_query(query: zenoh.Query) -> None:
            try:
                q.put_nowait(query)
            except queue.Full:
                with query:
                    if key == self.keys.episodes:
                        busy = {"ok": False, "reason": "busy", "retry_after_s": 0.5}
                        query.reply(key, json.dumps(busy))
                    else:
                        query.reply_err("busy")

        return on_query

    def _work(
        self, q: queue.Queue[zenoh.Query | None], handle: Callable[[zenoh.Query], None]
    ) -> None:
        while (query := q.get()) is not None:
            with query:
                try:
                    handle(query)
                except Exception as e:  # a failed write must not end the service
                    traceback.print_exc(file=sys.stderr)
                    query.reply_err(f"internal error: {type(e).__name__}: {e}")

    def _payload(self, query: zenoh.Query) -> bytes:
        payload = query.payload
        return b"" if payload is None else payload.to_bytes()

    def _handle_insert(self, query: zenoh.Query) -> None:
        try:
            message = decode(self._payload(query), self.max_bytes, expect=EpisodeMessage)
            reply = self.insert(message)
        except (WireError, ValueError) as e:
            self.metrics.malformed.inc()
            query.reply_err(f"malformed episode: {e}")
            return
        query.reply(self.keys.episodes, json.dumps(reply))

    def _handle_sample(self, query: zenoh.Query) -> None:
        try:
            request = decode(self._payload(query), self.max_bytes, expect=SampleRequest)
            batch = self.sample(request)
        except WireError as e:
            self.metrics.malformed.inc()
            query.reply_err(f"malformed sample request: {e}")
            return
        except Refused as e:
            if e.malformed:
                self.metrics.malformed.inc()
            query.reply_err(e.reason)
            return
        query.reply(self.keys.sample, encode(batch))

    def _on_status(self, query: zenoh.Query) -> None:
        with query:
            query.reply(self.keys.replay_status, json.dumps(self.status()))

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
        with self.lock:
            self.segments.close()
