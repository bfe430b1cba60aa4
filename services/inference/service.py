"""The inference role: the actors' network, in the learner's process on its device, serving
the ``keys.act`` queryable when ``cluster.inference = "central"`` (as in SEED RL).

- **Requests.** An encoded ActRequest: the observations an actor's draws left to the
  network (``services.actor.policy``), with each draw's noise std and seed. Every query
  carries the asker's 16-byte nonce as its attachment, and every reply, refusals included,
  is sealed for it with the learner's private key (``signed_replies``, service
  ``inference``); the actor checks it with the learner's public key. A query without a
  nonce is refused ``malformed`` unsigned.
- **Checks**, in the Zenoh callback before anything queues: the nonce; the payload's size
  and its arrays' decompressed size, at most ``act_request_bytes`` of
  ``cluster.inference_max_batch`` observations; decoding and validation (``wire``:
  dtypes, shapes, finite images in range, indices, stds and seeds >= 0); every structure
  and goal index against the run's graph (``act_request.request_inputs``); at most
  ``cluster.inference_max_batch`` observations.
  A failure is refused ``malformed`` with a one-line reason and counted in
  gspl_inference_malformed_messages_total.
- **Batching.** One worker thread takes the first queued request, then gathers more for at
  most ``cluster.inference_wait_ms``, up to ``cluster.inference_max_batch`` observations
  (``batching.gather``), runs them in one forward pass and answers each with its pixels.
  A full queue (``QUEUED_BATCHES`` batches' worth of observations) is refused ``busy``,
  which bounds the memory waiting requests hold. A reply that fails to go out is logged
  and the worker goes on.
- **Weights.** The network is a copy of the learner's, refreshed at each publish: the
  learner service hands every WeightsMessage it publishes to ``offer`` (a reference, on
  its update thread), and the worker loads the newest before its next batch. So the role
  acts with the weights actors would hold with local inference, in fp32 as they do, and
  each reply names their version and the learner's incarnation. Before the first publish
  it refuses ``not_ready``.
"""

from __future__ import annotations

import logging
import queue
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
import zenoh

from common.bus import Keys
from common.config import Config
from common.goal_graph import GoalGraph
from common.metrics import InferenceMetrics
from common.network import build_network
from common.signed_replies import ReplyKind, seal_reply
from common.signing import NONCE_BYTES, Signer
from common.wire import (
    ActReply,
    ActRequest,
    Refusal,
    WeightsMessage,
    WireError,
    act_request_bytes,
    decode,
    encode,
)
from services.actor.act_request import request_inputs
from services.actor.episode_loop import PolicyInput
from services.actor.policy import Draw, NetworkActions
from services.inference.batching import gather

QUEUED_BATCHES = 8
"""Forward passes' worth of observations that may wait before more are refused ``busy``."""
POLL_S = 0.2
"""How often the idle worker checks whether it should stop."""

log = logging.getLogger(__name__)


@dataclass
class _Asked:
    """A checked request waiting for its batch."""

    query: zenoh.Query
    nonce: bytes
    request_id: int
    inputs: list[PolicyInput]
    draws: list[Draw]


class InferenceService:
    """The actors' network behind ``keys.act``, with one batching worker thread."""

    def __init__(
        self,
        cfg: Config,
        graph: GoalGraph,
        signer: Signer,
        metrics: InferenceMetrics,
        device: torch.device,
        incarnation: bytes,
    ) -> None:
        if signer.run != cfg.run.name:
            raise ValueError(f"the key is run {signer.run!r}'s, not {cfg.run.name!r}'s")
        self.graph, self.signer, self.metrics = graph, signer, metrics
        self.keys = Keys(cfg.run.name)
        self.incarnation = incarnation.hex()
        self.max_batch = cfg.cluster.inference_max_batch
        self.wait_s = cfg.cluster.inference_wait_ms / 1000.0
        self.max_bytes = min(cfg.cluster.max_message_bytes, act_request_bytes(self.max_batch))
        model = build_network(graph, cfg).requires_grad_(False)
        self.actions = NetworkActions(model, graph, device)
        self._pending: WeightsMessage | None = None
        self._lock = threading.Lock()
        self._queue: queue.Queue[_Asked] = queue.Queue()
        self._queued = 0  # observations waiting in the queue
        self._queued_lock = threading.Lock()
        self._stop = threading.Event()
        self._worker: threading.Thread | None = None
        self._declared: list[Any] = []

    def offer(self, weights: WeightsMessage) -> None:
        """The learner's publish listener: act with ``weights`` from the next batch on."""
        with self._lock:
            self._pending = weights

    def start(self, session: zenoh.Session) -> None:
        """Start the worker and declare the queryable."""
        self._worker = threading.Thread(target=self._work, name="inference", daemon=True)
        self._worker.start()
        self._declared.append(session.declare_queryable(self.keys.act, self._on_query))

    def close(self) -> None:
        """Undeclare the queryable and stop the worker; requests still queued get no reply."""
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
        self._stop.set()
        if self._worker is not None:
            self._worker.join()
        while not self._queue.empty():
            with self._queue.get_nowait().query:
                pass

    # -- requests ------------------------------------------------------------------------------
    def _on_query(self, query: zenoh.Query) -> None:
        nonce = b"" if query.attachment is None else query.attachment.to_bytes()
        if len(nonce) != NONCE_BYTES:
            self.metrics.malformed.inc()
            with query:
                detail = f"malformed act request: no {NONCE_BYTES}-byte nonce attached"
                query.reply_err(encode(Refusal.of("malformed", detail)))
            return
        try:
            asked = self._check(query, nonce)
        except (WireError, ValueError) as exc:
            self.metrics.malformed.inc()
            with query:
                self._refuse(query, nonce, Refusal.of("malformed", f"malformed act request: {exc}"))
            return
        with self._queued_lock:
            room = self._queued + len(asked.inputs) <= QUEUED_BATCHES * self.max_batch
            if room:
                self._queued += len(asked.inputs)
                self._queue.put_nowait(asked)
        if not room:
            self.metrics.requests.labels(outcome="busy").inc()
            with query:
                self._refuse(query, nonce, Refusal.of("busy"))

    def _check(self, query: zenoh.Query, nonce: bytes) -> _Asked:
        """The request of ``query`` once every check passes; raises WireError or ValueError."""
        size = 0 if query.payload is None else len(query.payload)
        if size > self.max_bytes:  # refused before it is read: no large payload is decoded
            raise ValueError(
                f"{size} bytes exceed the {self.max_bytes} of {self.max_batch} observations "
                "(cluster.inference_max_batch)"
            )
        payload = b"" if query.payload is None else query.payload.to_bytes()
        request = decode(payload, self.max_bytes, expect=ActRequest)
        inputs, draws = request_inputs(request, self.graph)
        if len(inputs) > self.max_batch:
            raise ValueError(
                f"{len(inputs)} observations exceed cluster.inference_max_batch={self.max_batch}"
            )
        return _Asked(query, nonce, request.request_id, inputs, draws)

    def _refuse(self, query: zenoh.Query, nonce: bytes, refusal: Refusal) -> None:
        query.reply_err(self._sealed(nonce, Refusal, encode(refusal)))

    def _sealed(self, nonce: bytes, kind: ReplyKind, body: bytes) -> bytes:
        return seal_reply(self.signer, nonce, kind, body, "inference")

    # -- the worker ----------------------------------------------------------------------------
    def _work(self) -> None:
        carried: _Asked | None = None
        while not self._stop.is_set():
            if carried is None:
                try:
                    carried = self._queue.get(timeout=POLL_S)
                except queue.Empty:
                    continue
            batch, carried = gather(
                self._queue, carried, lambda a: len(a.inputs), self.max_batch, self.wait_s
            )
            with self._queued_lock:
                self._queued -= sum(len(a.inputs) for a in batch)
            self._answer(batch)
        if carried is not None:
            with carried.query:
                pass

    def _answer(self, batch: list[_Asked]) -> None:
        """One forward pass for the batch, then each request's reply."""
        inputs = [p for asked in batch for p in asked.inputs]
        draws = [d for asked in batch for d in asked.draws]
        try:
            self._refresh()
            pixels = self.actions.pixels(inputs, draws) if self.actions.version >= 0 else None
        except Exception as e:  # a failed pass must not end the role
            log.exception("an inference batch failed")
            self.metrics.requests.labels(outcome="internal").inc(len(batch))
            self._refuse_all(batch, Refusal.of("internal", f"{type(e).__name__}: {e}"))
            return
        if pixels is None:
            self.metrics.requests.labels(outcome="not_ready").inc(len(batch))
            self._refuse_all(batch, Refusal.of("not_ready", "no weights published yet"))
            return
        self.metrics.batch_size.observe(len(inputs))
        self.metrics.observations.inc(len(inputs))
        start = 0
        for asked in batch:
            end = start + len(asked.inputs)
            reply = ActReply(
                asked.request_id,
                self.actions.version,
                self.incarnation,
                np.array(pixels[start:end], dtype=np.int16),
            )
            start = end
            try:
                with asked.query:
                    sealed = self._sealed(asked.nonce, ActReply, encode(reply))
                    asked.query.reply(self.keys.act, sealed)
            except Exception:  # one reply that fails to go out must not end the role
                log.exception("an inference reply failed")
                continue
            self.metrics.requests.labels(outcome="answered").inc()

    def _refuse_all(self, batch: list[_Asked], refusal: Refusal) -> None:
        for asked in batch:
            try:
                with asked.query:
                    self._refuse(asked.query, asked.nonce, refusal)
            except Exception:
                log.exception("an inference refusal failed")

    def _refresh(self) -> None:
        """Load the newest published weights, if new ones came."""
        with self._lock:
            weights, self._pending = self._pending, None
        if weights is not None:
            self.actions.load(weights)
            self.metrics.policy_version.set(weights.version)
