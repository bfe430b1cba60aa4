"""The learner service: double DQN on batches pulled from replay, versioned weights out.

- Batches come from the input pipeline (``services.learner.fetch``): ``IN_FLIGHT`` sample
  requests in flight, each reply checked (sealed by replay's key for its nonce), decoded,
  validated, dequantized and on the learner's device before it reaches the bounded queue
  the update loop reads: the update never waits on replay or on a host copy while
  batches arrive. Status queries carry a fresh nonce too, and only replies sealed with
  replay's key for it are read: any other is counted in
  gspl_learner_replies_rejected_total by kind and reason and taken for no reply.
- The update loop (the caller's thread, ``run``) applies ``DDQNLearner.update`` and every
  ``publish_every_updates`` updates puts the weights as a WeightsMessage on
  ``keys.weights``; the latest encoded message is served on ``keys.weights_latest``.
  Version 0 is the initial network, published at start; each publish adds one. Every
  payload is the encoded message sealed with the learner's Ed25519 private key
  (``signed_weights``), stamped with the version and this process's incarnation (16 random
  bytes drawn at start); a ``weights_latest`` reply's stamp also carries the nonce the
  asker attached, so the actor knows the reply, and the incarnation it names, are fresh.
  The body is signed through its SHA-256 digest, computed once per publish, so each reply
  costs one small Ed25519 signature. Actors hold only the public key.
- The learner, its checkpoints (``runs/<run>/checkpoints/latest.pt``, every
  ``checkpoint_every_s`` and when the loop stops), the update-and-publish step and the run
  record are the agent's (``services.learner.agent``), as in ``gspl train``. A restart
  resumes from the checkpoint: the update count carries on (gspl_learner_updates_total and
  target_syncs_total start from the saved counts) and the first publish is one past the
  last version published, so actors, which accept only newer versions, take it at once.
- The run record (``run_record``): a poller thread asks replay for its RunStatus every
  ``STATUS_EVERY_S``; the loop appends metrics lines to ``runs/<run>/metrics.jsonl`` and
  starts a greedy evaluation in a thread at every ``eval.every_env_steps``. Once replay
  answers ``finished`` (the env-step budget is spent and its updates are drawn), or an
  evaluation reaches ``run.stop_at_success``, the loop publishes the final weights,
  checkpoints, writes the last metrics record, evaluates the final weights, writes
  ``finished.json`` and returns True; the process exits 0 (and ``gspl up`` stops the rest).
- ``learner.precision = "auto"`` is resolved by the builder; the choice, its measured rates
  and the torch threads go into the run log, the metrics and ``finished.json``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

import torch
import zenoh

from common.bus import Keys
from common.config import Config
from common.goal_graph import GoalGraph
from common.metrics import LearnerMetrics
from common.network import build_network
from common.run_dir import RunDir
from common.run_graph import run_graph
from common.run_secret import RunKeys
from common.signed_replies import new_nonce
from common.signed_weights import OVERHEAD, Stamp, new_incarnation, seal_weights
from common.signing import NONCE_BYTES, digest
from common.wire import (
    MAX_REFUSAL_BYTES,
    Refusal,
    RunStatus,
    WeightsMessage,
    WireError,
    decode,
    encode,
    weights_message_bytes,
)
from services.learner.agent import CheckpointClock, build_agent
from services.learner.fetch import SAMPLE_TIMEOUT_S, SampleFetcher
from services.learner.run_record import Evaluate

log = logging.getLogger(__name__)

STATUS_EVERY_S = 1.0
"""Period of the replay status query behind the run record."""
RATE_WINDOW_S = 2.0
"""Window of the updates/s gauge."""
MAX_STATUS_BYTES = 1 << 20


def check_weights_fit(network: torch.nn.Module, max_message_bytes: int) -> None:
    """Raise ValueError if the network's signed weights may not fit in one message: Zenoh
    would drop every broadcast, and actors would never act with a learned policy."""
    shapes = {name: tuple(t.shape) for name, t in network.state_dict().items()}
    needed = weights_message_bytes(shapes) + OVERHEAD
    if needed > max_message_bytes:
        raise ValueError(
            f"the network's signed weights take up to {needed} bytes, above "
            f"cluster.max_message_bytes={max_message_bytes}: raise it (and give a router "
            "the same --max-message-bytes)"
        )


def check_run_weights_fit(cfg: Config) -> None:
    """``check_weights_fit`` for the network a run's learner builds, before anything starts
    (``gspl up``, an experiment's cluster cell): a learner that refuses to start would only be
    restarted."""
    check_weights_fit(build_network(run_graph(cfg), cfg), cfg.cluster.max_message_bytes)


class LearnerService:
    """Drives the run's agent from sampled batches: fetchers, signed weights, checkpoints."""

    def __init__(
        self,
        cfg: Config,
        run: RunDir,
        graph: GoalGraph,
        metrics: LearnerMetrics,
        device: torch.device,
        evaluate: Evaluate | None = None,
        *,
        key: RunKeys,
    ) -> None:
        if key.run != run.name:
            raise ValueError(f"the key is run {key.run!r}'s, not {run.name!r}'s")
        self.key = key
        self.signer = key.signer("learner")
        self.replay_key = key.replay_public
        self.incarnation = new_incarnation()
        self.keys = Keys(run.name)
        self.state_size = graph.state_size
        self.cfg, self.run_dir, self.metrics, self.device = cfg, run, metrics, device
        self._latest: tuple[Stamp, bytes, bytes] | None = None
        """The last publish's stamp, encoded message and its digest."""
        self._latest_lock = threading.Lock()
        self.publish_listeners: list[Callable[[WeightsMessage], None]] = []
        """Told of every WeightsMessage published, on the update thread (the inference role)."""
        self._publisher: zenoh.Publisher | None = None
        self.agent = build_agent(
            cfg,
            run,
            graph,
            device,
            self._send_weights,
            threads=torch.get_num_threads(),
            evaluate=evaluate,
            resume=run.latest_checkpoint.exists(),
            background=True,
            metrics=metrics,
            check_network=lambda net: check_weights_fit(net, cfg.cluster.max_message_bytes),
        )
        self.learner, self.recorder = self.agent.learner, self.agent.recorder
        self.fetcher = SampleFetcher(
            self.keys,
            self.replay_key,
            metrics,
            batch_size=cfg.learner.batch_size,
            state_size=graph.state_size,
            meta_actions=self.learner.online.meta_actions,
            heightmap_max_m=cfg.model.heightmap_max_m,
            max_message_bytes=cfg.cluster.max_message_bytes,
            device=device,
            progress=lambda: (self.learner.updates, self.incarnation.hex()),
        )
        self.status: RunStatus | None = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._declared: list[Any] = []

    @property
    def version(self) -> int:
        """Version of the last published weights."""
        return self.agent.version

    def checkpoint(self) -> None:
        """Write the agent's ``latest.pt``."""
        self.agent.checkpoint()

    # -- weights -------------------------------------------------------------------------------
    def publish(self) -> None:
        """Publish the online weights, signed, as the next version."""
        self.agent.publish()

    def _send_weights(self, message: WeightsMessage) -> None:
        """The agent's weights sink: sign, keep as the latest, broadcast, tell the listeners."""
        body = encode(message)
        stamp, body_digest = Stamp(self.incarnation, message.version), digest(body)
        data = seal_weights(self.signer, stamp, body_digest, body)
        with self._latest_lock:
            self._latest = stamp, body, body_digest
        if self._publisher is not None:
            self._publisher.put(data)
        for listener in self.publish_listeners:
            listener(message)

    def _on_weights_query(self, query: zenoh.Query) -> None:
        with query:
            if query.payload is not None and len(query.payload) > 0:
                self.metrics.malformed.inc()
                detail = "malformed weights query: weights_latest takes no payload"
                query.reply_err(encode(Refusal.of("malformed", detail)))
                return
            nonce = b"" if query.attachment is None else query.attachment.to_bytes()
            if len(nonce) != NONCE_BYTES:
                self.metrics.malformed.inc()
                detail = f"malformed weights query: no {NONCE_BYTES}-byte nonce attached"
                query.reply_err(encode(Refusal.of("malformed", detail)))
                return
            with self._latest_lock:
                latest = self._latest
            assert latest is not None  # published before the queryable is declared
            stamp, body, body_digest = latest
            reply = Stamp(stamp.incarnation, stamp.version, nonce)
            query.reply(
                self.keys.weights_latest, seal_weights(self.signer, reply, body_digest, body)
            )

    # -- status ------------------------------------------------------------------------------
    def _poll_status(self, session: zenoh.Session) -> None:
        while not self._stop.is_set():
            nonce = new_nonce()
            try:
                replies = session.get(
                    self.keys.replay_status, attachment=nonce, timeout=SAMPLE_TIMEOUT_S
                )
                for reply in replies:
                    if reply.ok is None:  # a refusal (busy): counted if forged, else skipped
                        self.fetcher.open(
                            "status", nonce, Refusal, reply.err.payload, MAX_REFUSAL_BYTES
                        )
                        continue
                    body = self.fetcher.open(
                        "status", nonce, RunStatus, reply.ok.payload, MAX_STATUS_BYTES
                    )
                    if body is None:
                        continue
                    try:
                        self.status = decode(body, MAX_STATUS_BYTES, RunStatus)
                    except WireError:
                        self.metrics.malformed.inc()
            except zenoh.ZError:
                if self._stop.is_set():
                    return
            self._stop.wait(STATUS_EVERY_S)

    # -- lifecycle -----------------------------------------------------------------------------
    def start(self, session: zenoh.Session) -> None:
        """Publish the current weights, then declare the latest-weights queryable and the
        token (so every answer carries weights), and start the fetchers."""
        log.info("learner incarnation %s", self.incarnation.hex())
        self._publisher = session.declare_publisher(self.keys.weights)
        self.publish()
        self._declared.append(
            session.declare_queryable(self.keys.weights_latest, self._on_weights_query)
        )
        self._declared.append(session.liveliness().declare_token(self.keys.alive("learner", 0)))
        poller = threading.Thread(
            target=self._poll_status, args=(session,), name="learner-status", daemon=True
        )
        poller.start()
        self._threads.append(poller)
        self.fetcher.start(session)

    def run(self, stop: threading.Event) -> bool:
        """Update until ``stop`` is set or the run is finished, then checkpoint; True when
        the run finished (its summary is in ``finished.json``)."""
        clock = CheckpointClock(self.cfg.learner.checkpoint_every_s)
        window_start, window_updates = time.monotonic(), self.learner.updates
        finished = False
        while not stop.is_set():
            batch = self.fetcher.get(timeout=0.2)
            if batch is not None:
                self.agent.learn(batch)
            elif self.fetcher.drained():
                finished = True
                break
            status = self.status
            if status is not None:
                self.recorder.tick(status, self.learner)
                if self.recorder.target_reached is not None:
                    finished = True
                    break
            now = time.monotonic()
            if now - window_start >= RATE_WINDOW_S:
                rate = (self.learner.updates - window_updates) / (now - window_start)
                self.metrics.updates_per_s.set(rate)
                window_start, window_updates = now, self.learner.updates
            if clock.due():
                self.checkpoint()
        if finished:
            # at a target, replay's latest status (actors go on until gspl up stops them)
            at_target = self.recorder.target_reached is not None
            self.agent.finish(self._latest_status if at_target else self._final_status)
        else:
            self.checkpoint()
        return finished

    def _latest_status(self) -> RunStatus:
        """The poller's latest status (a target is checked only once one has come)."""
        assert self.status is not None
        return self.status

    def _final_status(self) -> RunStatus:
        """A status read after the run finished (the poller's figures may lag by a period)."""
        deadline = time.monotonic() + 3 * STATUS_EVERY_S + SAMPLE_TIMEOUT_S
        while time.monotonic() < deadline:
            status = self.status
            if status is not None and status.finished:
                return status
            time.sleep(0.1)
        if self.status is None:
            raise RuntimeError("the run finished but replay never reported its status")
        return self.status

    def close(self) -> None:
        """Stop the fetchers and undeclare everything (the caller closes the session)."""
        self._stop.set()
        self.fetcher.stop()
        self.recorder.close()
        for entity in reversed(self._declared):
            entity.undeclare()
        self._declared.clear()
        if self._publisher is not None:
            self._publisher.undeclare()
            self._publisher = None
        for thread in self._threads:
            thread.join(timeout=SAMPLE_TIMEOUT_S + 1.0)
