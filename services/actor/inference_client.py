"""The actor's side of central inference (``cluster.inference = "central"``): the network's
part of each action, asked of the inference role in the learner's process (``keys.act``).

``CentralActions.pixels`` sends the inputs and their draws as one ActRequest with a fresh
nonce as the query's attachment, and reads only a reply the learner's key sealed for that
nonce (``signed_replies``, service ``inference``): any other is counted in
gspl_actor_replies_rejected_total{kind="act"} by reason and taken for no reply. A reply
counts when it answers this request (its id, one pixel per observation); its weights
version is what the actor's episodes record, and a change of its learner incarnation is
logged. Every reply is fresh (it names our nonce), so a restarted learner is followed at
its first answer and no recorded reply passes. No valid reply in time, a signed refusal
(busy, ...) or a reply that does not answer the request is counted in
gspl_actor_act_retries_total by reason and asked again after a backoff (doubling from
``MIN_BACKOFF_S`` to ``MAX_BACKOFF_S``), until answered or until ``stop`` is set, which
raises ``Stopped``.
"""

from __future__ import annotations

import itertools
import logging
import threading
from collections.abc import Sequence

import zenoh

from common.bus import Keys
from common.metrics import ActorMetrics
from common.signed_replies import ReplyKind, ReplyRejected, new_nonce, open_reply
from common.signing import Verifier
from common.wire import (
    MAX_REFUSAL_BYTES,
    ActReply,
    Refusal,
    WireError,
    act_reply_bytes,
    decode,
    encode,
)
from services.actor.act_request import act_request
from services.actor.episode_loop import PolicyInput
from services.actor.policy import Draw, Pixel

ACT_TIMEOUT_S = 5.0
"""How long one action request waits for the inference role."""
MIN_BACKOFF_S, MAX_BACKOFF_S = 0.05, 2.0
"""Retry delays after a request that got no valid answer."""
LOGGED = 1
"""Retries logged at the start of a row of them; after that every hundredth."""

log = logging.getLogger(__name__)


class Stopped(Exception):
    """The actor was told to stop while it waited for the inference role."""


class CentralActions:
    """Actions from the inference role, for one actor."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        learner_key: Verifier,
        metrics: ActorMetrics,
        stop: threading.Event,
        timeout_s: float = ACT_TIMEOUT_S,
    ) -> None:
        self.session, self.keys, self.learner_key = session, keys, learner_key
        self.metrics, self.stop, self.timeout_s = metrics, stop, timeout_s
        self.version = -1
        """The weights version of the last reply (-1 before any)."""
        self.incarnation = ""
        """The learner incarnation (hex) of the last reply."""
        self._ids = itertools.count()
        self._retries = 0

    def pixels(self, inputs: Sequence[PolicyInput], draws: Sequence[Draw]) -> list[Pixel]:
        """The pixel each draw picks on its input's Q-map, as the inference role computes
        it; retries until answered, raises Stopped once ``stop`` is set."""
        request_id = next(self._ids)
        payload = encode(act_request(request_id, inputs, draws))
        backoff = MIN_BACKOFF_S
        while True:
            answer = self._ask(payload, request_id, len(inputs))
            if isinstance(answer, list):
                if self._retries:
                    log.info("the inference role answers again after %d retries", self._retries)
                self._retries = 0
                return answer
            reason, detail = answer
            self.metrics.act_retries.labels(reason=reason).inc()
            self._retries += 1
            if self._retries <= LOGGED or self._retries % 100 == 0:
                log.warning("action request retry #%d (%s): %s", self._retries, reason, detail)
            if self.stop.wait(backoff):
                raise Stopped
            backoff = min(2 * backoff, MAX_BACKOFF_S)

    def _ask(self, payload: bytes, request_id: int, size: int) -> list[Pixel] | tuple[str, str]:
        """The pixels of one query, or why there are none: an ``ACT_RETRIES`` reason and a
        detail."""
        nonce = new_nonce()
        outcome = ("unanswered", "no valid reply")
        try:
            replies = self.session.get(
                self.keys.act, payload=payload, attachment=nonce, timeout=self.timeout_s
            )
            for reply in replies:
                ok = reply.ok is not None
                sample = reply.ok if ok else reply.err
                kind: ReplyKind = ActReply if ok else Refusal
                max_bytes = act_reply_bytes(size) if ok else MAX_REFUSAL_BYTES
                body = self._open(nonce, kind, sample.payload.to_bytes(), max_bytes)
                if body is None:
                    continue
                try:
                    message = decode(body, max_bytes, kind)
                except WireError as exc:
                    self.metrics.malformed.inc()
                    outcome = ("bad_reply", str(exc))
                    continue
                if isinstance(message, Refusal):
                    outcome = ("refused", f"{message.reason}: {message.detail}")
                    continue
                if message.request_id != request_id or len(message.pixels) != size:
                    outcome = (
                        "bad_reply",
                        f"{len(message.pixels)} pixels for request {message.request_id}, "
                        f"asked {size} for request {request_id}",
                    )
                    continue
                self._follow(message)
                return [(int(x), int(y)) for x, y in message.pixels]
        except zenoh.ZError as exc:
            return "unanswered", str(exc)
        return outcome

    def _open(
        self, nonce: bytes, kind: ReplyKind, payload: bytes, max_bytes: int
    ) -> memoryview | None:
        """The body of a reply the learner's key sealed for ``nonce``; None, counted, for
        any other."""
        try:
            return open_reply(self.learner_key, nonce, kind, payload, max_bytes, "inference")
        except ReplyRejected as e:
            self.metrics.replies_rejected.labels(kind="act", reason=e.reason).inc()
            return None

    def _follow(self, reply: ActReply) -> None:
        if reply.incarnation != self.incarnation:
            log.info(
                "actions from learner incarnation %s, weights version %d",
                reply.incarnation[:8],
                reply.policy_version,
            )
        self.version, self.incarnation = reply.policy_version, reply.incarnation
