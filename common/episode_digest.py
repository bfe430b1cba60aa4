"""The digest that names an episode: blake2b (16 bytes) of its canonical wire encoding.

Replay recognises a resend by it, and an actor's ack log records it, so both sides name an
episode the same way.
"""

from __future__ import annotations

import hashlib

from common.wire import EpisodeMessage, encode

DIGEST_BYTES = 16


def payload_digest(payload: bytes) -> bytes:
    """A digest of an episode's canonical wire encoding (``common.wire.encode``)."""
    return hashlib.blake2b(payload, digest_size=DIGEST_BYTES).digest()


def episode_digest(message: EpisodeMessage) -> bytes:
    """``payload_digest`` of the message's encoding."""
    return payload_digest(encode(message))
