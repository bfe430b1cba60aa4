"""Ed25519 envelopes: a payload that only the holder of one private key can have made.

A sealed payload is ``MAGIC || signature (64 bytes) || header || body``. ``body`` is the
exact wire encoding of a message; ``header`` is a fixed-length field of the envelope's
purpose (a weights stamp, a query's nonce). The signature is Ed25519 over
``MAGIC || len(label) (1 byte) || label || len(run) (2 bytes, big-endian) || run (UTF-8) ||
header || SHA-256(body)``: the label names the purpose and the run name the run, so a
signature cannot be replayed into another purpose or run. The body is signed through its
SHA-256 digest, not whole: Ed25519 hashes a signed message with SHA-512 twice (once to
verify), so a 41 MB body would cost two full passes per signature where the digest costs
one, and a digest is computed once for a body signed many times (the learner signs the
same weights for every latest-weights query, each with its own nonce). ``open`` checks the
signature before anything parses the body.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

MAGIC = b"GSPLED25"
"""Prefix of a sealed payload (a wire message starts with a msgpack map byte, never 'G')."""
SIGNATURE_BYTES = 64
NONCE_BYTES = 16
"""Length of a query's nonce (sent as the query's attachment)."""
SEAL_OVERHEAD = len(MAGIC) + SIGNATURE_BYTES
"""Bytes an envelope adds to a payload, its header aside."""

Buffer = bytes | bytearray | memoryview


class Unauthenticated(ValueError):
    """A payload without a valid signature of the expected key; the text says what is wrong."""


class Unsigned(Unauthenticated):
    """A payload that is not an envelope at all (too short, or without ``MAGIC``)."""


def digest(body: Buffer) -> bytes:
    """The SHA-256 digest through which a body is signed."""
    return hashlib.sha256(body).digest()


def _signed(run: str, label: bytes, header: bytes, body_digest: bytes) -> bytes:
    name = run.encode()
    if len(label) > 0xFF or len(name) > 0xFFFF:
        raise ValueError("label or run name too long")
    return b"".join(
        (MAGIC, bytes([len(label)]), label, len(name).to_bytes(2, "big"), name, header, body_digest)
    )


@dataclass(frozen=True)
class Verifier:
    """A run's public key for one role: checks envelopes that role sealed."""

    run: str
    public: Ed25519PublicKey = field(repr=False)

    @classmethod
    def from_pem(cls, run: str, pem: bytes) -> Verifier:
        """The key in a PEM SubjectPublicKeyInfo; raises ValueError for anything else."""
        key = serialization.load_pem_public_key(pem)
        if not isinstance(key, Ed25519PublicKey):
            raise ValueError("not an Ed25519 public key")
        return cls(run, key)

    def to_pem(self) -> bytes:
        """The key as a PEM SubjectPublicKeyInfo."""
        return self.public.public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )

    def open(self, label: bytes, header_bytes: int, payload: Buffer) -> tuple[bytes, memoryview]:
        """``(header, body)`` of a payload this key's holder sealed for ``label`` (the body a
        view, not a copy); raises Unsigned for an unsigned payload, Unauthenticated for a
        signature that does not match."""
        view = memoryview(payload).cast("B")
        start = SEAL_OVERHEAD + header_bytes
        if len(view) < start or view[: len(MAGIC)] != MAGIC:
            raise Unsigned("payload is not signed")
        signature = bytes(view[len(MAGIC) : SEAL_OVERHEAD])
        header, body = bytes(view[SEAL_OVERHEAD:start]), view[start:]
        try:
            self.public.verify(signature, _signed(self.run, label, header, digest(body)))
        except InvalidSignature:
            raise Unauthenticated(f"signature does not match the key of run {self.run!r}") from None
        return header, body


@dataclass(frozen=True)
class Signer:
    """A run's private key for one role: seals payloads."""

    run: str
    private: Ed25519PrivateKey = field(repr=False)

    @classmethod
    def generate(cls, run: str) -> Signer:
        """A new random key."""
        return cls(run, Ed25519PrivateKey.generate())

    @classmethod
    def from_pem(cls, run: str, pem: bytes) -> Signer:
        """The key in an unencrypted PEM PKCS8; raises ValueError for anything else."""
        key = serialization.load_pem_private_key(pem, password=None)
        if not isinstance(key, Ed25519PrivateKey):
            raise ValueError("not an Ed25519 private key")
        return cls(run, key)

    def to_pem(self) -> bytes:
        """The key as an unencrypted PEM PKCS8."""
        return self.private.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )

    @property
    def verifier(self) -> Verifier:
        """The matching public key."""
        return Verifier(self.run, self.private.public_key())

    def signature(self, label: bytes, header: bytes, body_digest: bytes) -> bytes:
        """``MAGIC || signature || header``: what goes before a body of that digest."""
        return MAGIC + self.private.sign(_signed(self.run, label, header, body_digest)) + header

    def seal(self, label: bytes, header: bytes, body: Buffer) -> bytes:
        """``body`` sealed for ``label`` with ``header``."""
        return self.signature(label, header, digest(body)) + bytes(body)
