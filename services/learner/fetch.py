"""The learner's input pipeline: sample requests to replay, checked batches on the device.

``in_flight`` fetcher threads each send a blocking ``session.get(keys.sample)`` with a fresh
nonce, open the reply only if replay sealed it for that nonce (``signed_replies``), decode
and validate the batch, dequantize it and move it to the learner's device (on CUDA from
pinned host memory, non-blocking), and put it on a bounded queue. The update thread only
takes ready batches (``get``): no decoding, checking or host copy runs on it. A refusal
(``not_ready``, ``rate_limited``, ``busy``) or no answer makes that fetcher back off
(doubling from ``MIN_BACKOFF_S`` up to ``MAX_BACKOFF_S``) and ask again; ``finished`` sets
``finished``, after which no fetcher asks again, and ``drained`` is true once every request
still in flight has been answered and its batch taken. A malformed answer is counted
(gspl_learner_malformed_messages) and dropped, a reply sealed by anyone else is counted by
kind and reason (gspl_learner_replies_rejected) and taken for no reply.
"""

from __future__ import annotations

import itertools
import queue
import threading
import time
from collections.abc import Callable

import torch
import zenoh

from common.batch import TensorBatch, batch_from_arrays, batch_to_tensors
from common.bus import Keys
from common.metrics import LearnerMetrics
from common.signed_replies import ReplyKind, ReplyRejected, new_nonce, open_reply
from common.signing import Verifier
from common.wire import (
    MAX_REFUSAL_BYTES,
    Refusal,
    SampleBatch,
    SampleRequest,
    WireError,
    decode,
    encode,
)

IN_FLIGHT = 3
"""Sample requests kept in flight (one fetcher thread each)."""
SAMPLE_TIMEOUT_S = 2.0
"""How long one sample request waits for replay."""
MIN_BACKOFF_S, MAX_BACKOFF_S = 0.02, 1.0
"""Retry delays of a fetcher after a refusal or no answer."""
REFUSALS = frozenset({"not_ready", "rate_limited", "busy", "finished"})
"""Refusals after which a fetcher asks again later (any other counts as an error)."""

Progress = Callable[[], tuple[int, str]]
"""The asking learner's (updates, incarnation hex), sent with every request."""
Observe = Callable[[float, int], None]
"""Told of every batch received: its round trip in seconds and its reply's bytes."""


class SampleFetcher:
    """Batches of ``batch_size`` from replay, ready on ``device``, ``in_flight`` at a time."""

    def __init__(
        self,
        keys: Keys,
        replay_key: Verifier,
        metrics: LearnerMetrics,
        *,
        batch_size: int,
        state_size: int,
        meta_actions: int,
        heightmap_max_m: float,
        max_message_bytes: int,
        device: torch.device,
        progress: Progress,
        in_flight: int = IN_FLIGHT,
        observe: Observe | None = None,
    ) -> None:
        if in_flight < 1:
            raise ValueError(f"need at least one sample request in flight, got {in_flight}")
        self.keys, self.replay_key, self.metrics = keys, replay_key, metrics
        self.batch_size, self.state_size, self.meta_actions = batch_size, state_size, meta_actions
        self.heightmap_max_m, self.max_bytes = heightmap_max_m, max_message_bytes
        self.device, self.progress, self.in_flight = device, progress, in_flight
        self.observe = observe
        self.finished = threading.Event()
        """Set once replay answered ``finished``: the budget is spent and its updates drawn."""
        self._batches: queue.Queue[TensorBatch] = queue.Queue(in_flight)
        self._in_hand = 0  # batches fetched and not yet queued
        self._in_hand_lock = threading.Lock()
        self._stop = threading.Event()
        self._ids = itertools.count()
        self._threads: list[threading.Thread] = []

    def start(self, session: zenoh.Session) -> None:
        """Start the fetcher threads on ``session``."""
        for i in range(self.in_flight):
            thread = threading.Thread(
                target=self._loop, args=(session,), name=f"learner-fetch-{i}", daemon=True
            )
            thread.start()
            self._threads.append(thread)

    def get(self, timeout: float) -> TensorBatch | None:
        """The next ready batch, or None if none came within ``timeout`` seconds."""
        try:
            return self._batches.get(timeout=timeout)
        except queue.Empty:
            return None

    def drained(self) -> bool:
        """True once replay said ``finished`` and every fetched batch has been taken."""
        with self._in_hand_lock:
            in_hand = self._in_hand
        return self.finished.is_set() and in_hand == 0 and self._batches.empty()

    def stop(self) -> None:
        """Stop the fetchers and wait for them (each ends within one request's timeout)."""
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=SAMPLE_TIMEOUT_S + 1.0)
        self._threads.clear()

    def fetch_one(self, session: zenoh.Session) -> TensorBatch | str:
        """One sample request: the batch, on the device, or why there is none."""
        request_id, nonce = next(self._ids), new_nonce()
        updates, incarnation = self.progress()
        request = encode(SampleRequest(request_id, self.batch_size, updates, incarnation))
        started = time.perf_counter()
        outcome: TensorBatch | str = "no_reply"
        replies = session.get(
            self.keys.sample, payload=request, attachment=nonce, timeout=SAMPLE_TIMEOUT_S
        )
        for reply in replies:
            if reply.err is not None:
                body = self.open("sample", nonce, Refusal, reply.err.payload, MAX_REFUSAL_BYTES)
                if body is None:
                    continue
                try:
                    refusal = decode(body, MAX_REFUSAL_BYTES, Refusal)
                except WireError:
                    self.metrics.malformed.inc()
                    outcome = "malformed"
                    continue
                outcome = refusal.reason if refusal.reason in REFUSALS else "error"
                continue
            payload = reply.ok.payload
            body = self.open("sample", nonce, SampleBatch, payload, self.max_bytes)
            if body is None:
                continue
            try:
                message = decode(body, self.max_bytes, expect=SampleBatch)
                if message.request_id != request_id:
                    raise ValueError(f"reply to request {message.request_id}, not {request_id}")
                batch = batch_from_arrays(message.arrays, self.state_size, self.meta_actions)
            except (WireError, ValueError):
                self.metrics.malformed.inc()
                outcome = "malformed"
                continue
            latency = time.perf_counter() - started
            self.metrics.sample_latency.observe(latency)
            if self.observe is not None:
                self.observe(latency, len(payload))
            outcome = batch_to_tensors(batch, self.device, self.heightmap_max_m)
        return outcome

    def open(
        self, kind: str, nonce: bytes, reply_kind: ReplyKind, payload: zenoh.ZBytes, max_bytes: int
    ) -> memoryview | None:
        """The body of a reply replay sealed for ``nonce``; None, counted, for any other."""
        try:
            return open_reply(self.replay_key, nonce, reply_kind, payload.to_bytes(), max_bytes)
        except ReplyRejected as e:
            self.metrics.replies_rejected.labels(kind=kind, reason=e.reason).inc()
            return None

    def _loop(self, session: zenoh.Session) -> None:
        backoff = MIN_BACKOFF_S
        while not self._stop.is_set() and not self.finished.is_set():
            with self._in_hand_lock:
                self._in_hand += 1  # counted before the request, so no batch is ever uncounted
            try:
                outcome = self.fetch_one(session)
            except zenoh.ZError:
                outcome = "error"
            if isinstance(outcome, str):
                with self._in_hand_lock:
                    self._in_hand -= 1
                if self._stop.is_set():
                    return
                self.metrics.sample_refused.labels(reason=outcome).inc()
                if outcome == "finished":
                    self.finished.set()
                self._stop.wait(backoff)
                backoff = min(2 * backoff, MAX_BACKOFF_S)
                continue
            backoff = MIN_BACKOFF_S
            while not self._stop.is_set():
                try:
                    self._batches.put(outcome, timeout=0.2)
                    break
                except queue.Full:
                    continue
            with self._in_hand_lock:
                self._in_hand -= 1
