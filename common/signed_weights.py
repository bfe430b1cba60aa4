"""The envelope of the learner's weights: a ``signing`` envelope whose header is a Stamp.

The stamp binds the weights to the learner that made them: its incarnation (16 random bytes
drawn when the learner process starts), the message's version, and the nonce of the query
answered (all zeros, ``BROADCAST``, for a broadcast on ``keys.weights``). A reply to a
``keys.weights_latest`` query that carries the asker's fresh nonce proves which incarnation
is current; a broadcast proves only that some incarnation of the run's learner made it.
"""

from __future__ import annotations

import secrets
from dataclasses import dataclass

from common.signing import NONCE_BYTES, SEAL_OVERHEAD, Buffer, Signer, Verifier

LABEL = b"gspl weights v2"
INCARNATION_BYTES = 16
BROADCAST = bytes(NONCE_BYTES)
"""The nonce of a broadcast (an asker's nonce is random, never all zeros)."""
HEADER_BYTES = INCARNATION_BYTES + 8 + NONCE_BYTES
OVERHEAD = SEAL_OVERHEAD + HEADER_BYTES
"""Bytes the envelope adds to an encoded WeightsMessage."""


def new_incarnation() -> bytes:
    """A learner process's incarnation id."""
    return secrets.token_bytes(INCARNATION_BYTES)


@dataclass(frozen=True)
class Stamp:
    """What a weights signature binds besides the body."""

    incarnation: bytes
    version: int
    nonce: bytes = BROADCAST

    def pack(self) -> bytes:
        """The envelope's header."""
        if len(self.incarnation) != INCARNATION_BYTES or len(self.nonce) != NONCE_BYTES:
            raise ValueError("incarnation or nonce of the wrong length")
        return self.incarnation + self.version.to_bytes(8, "big") + self.nonce

    @classmethod
    def unpack(cls, header: bytes) -> Stamp:
        """The stamp in a header of ``HEADER_BYTES``."""
        version = int.from_bytes(header[INCARNATION_BYTES : INCARNATION_BYTES + 8], "big")
        return cls(header[:INCARNATION_BYTES], version, header[INCARNATION_BYTES + 8 :])


def seal_weights(signer: Signer, stamp: Stamp, body_digest: bytes, body: Buffer) -> bytes:
    """The payload for ``body`` (an encoded WeightsMessage of digest ``body_digest``)."""
    return signer.signature(LABEL, stamp.pack(), body_digest) + bytes(body)


def open_weights(verifier: Verifier, payload: Buffer) -> tuple[Stamp, memoryview]:
    """The stamp and body of weights the learner sealed; raises signing.Unauthenticated."""
    header, body = verifier.open(LABEL, HEADER_BYTES, payload)
    return Stamp.unpack(header), body
