"""Signed replies: ``signing`` envelopes bound to the query they answer, of replay (its
key) and of the inference role (the learner's key).

Every query to replay (``keys.episodes``, ``keys.sample``, ``keys.replay_status``) and to the
inference role (``keys.act``) carries a fresh random nonce of ``NONCE_BYTES`` as its Zenoh
attachment (``new_nonce``). The service seals every reply to it, error replies included,
with its private key: label ``LABELS[service, kind]`` (one per service and reply kind), the
query's nonce as header, the encoded message as body. A query without such a nonce gets an
unsigned Refusal ``malformed``: there is nothing to bind a signature to, and askers refuse
it like any unsigned reply.

The asker opens a reply (``open_reply``) before anything parses it; the first failure is
the reason it is rejected for, one of ``REPLY_REJECT_REASONS``: longer than the reply kind
allows (``too_large``), not an envelope (``unsigned``), not signed by the service's key for
this reply kind (``bad_signature``), or signed for another query (``wrong_nonce``: a
recorded reply). A rejected reply counts as no reply.
"""

from __future__ import annotations

import hmac
import secrets
from typing import Literal

from common.metrics import REPLY_REJECT_REASONS
from common.signing import NONCE_BYTES, SEAL_OVERHEAD, Signer, Unauthenticated, Unsigned, Verifier
from common.wire import ActReply, InsertReply, Refusal, RunStatus, SampleBatch

__all__ = [
    "LABELS",
    "OVERHEAD",
    "REPLY_REJECT_REASONS",
    "ReplyKind",
    "ReplyRejected",
    "Service",
    "new_nonce",
    "open_reply",
    "seal_reply",
]

ReplyKind = type[InsertReply] | type[SampleBatch] | type[RunStatus] | type[Refusal] | type[ActReply]
Service = Literal["replay", "inference"]
REPLY_KINDS: dict[Service, tuple[ReplyKind, ...]] = {
    "replay": (InsertReply, SampleBatch, RunStatus, Refusal),
    "inference": (ActReply, Refusal),
}
"""The reply kinds each service seals."""
LABELS: dict[tuple[Service, ReplyKind], bytes] = {
    (service, kind): f"gspl {service} {kind.KIND} v1".encode()
    for service, kinds in REPLY_KINDS.items()
    for kind in kinds
}
"""The envelope label of each service's reply kinds."""
OVERHEAD = SEAL_OVERHEAD + NONCE_BYTES
"""Bytes the envelope adds to an encoded reply."""


class ReplyRejected(Exception):
    """A reply that fails a check; ``reason`` is one of REPLY_REJECT_REASONS."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


def new_nonce() -> bytes:
    """A query's nonce."""
    return secrets.token_bytes(NONCE_BYTES)


def seal_reply(
    signer: Signer, nonce: bytes, kind: ReplyKind, body: bytes, service: Service = "replay"
) -> bytes:
    """``body`` (an encoded ``kind`` message) sealed as ``service``'s reply to the query of
    ``nonce``."""
    if len(nonce) != NONCE_BYTES:
        raise ValueError(f"a nonce has {NONCE_BYTES} bytes, got {len(nonce)}")
    return signer.seal(LABELS[service, kind], nonce, body)


def open_reply(
    verifier: Verifier,
    nonce: bytes,
    kind: ReplyKind,
    payload: bytes,
    max_bytes: int,
    service: Service = "replay",
) -> memoryview:
    """The body of a ``kind`` reply of at most ``max_bytes`` that ``service`` sealed for the
    query of ``nonce``; raises ReplyRejected."""
    if len(payload) > max_bytes + OVERHEAD:
        raise ReplyRejected("too_large", f"{kind.KIND} reply of {len(payload)} bytes")
    try:
        header, body = verifier.open(LABELS[service, kind], NONCE_BYTES, payload)
    except Unsigned as exc:
        raise ReplyRejected("unsigned", f"{kind.KIND} reply: {exc}") from None
    except Unauthenticated as exc:
        raise ReplyRejected("bad_signature", f"{kind.KIND} reply: {exc}") from None
    if not hmac.compare_digest(header, nonce):
        raise ReplyRejected("wrong_nonce", f"{kind.KIND} reply to another query")
    return body
