"""What signing and verifying one weights message costs: Ed25519 against HMAC-SHA256.

The message is the encoded WeightsMessage of a freshly initialised network of the given
width (width 1: about 41 MB). Rows: ``hmac_sha256`` (the shared-secret scheme of old),
``ed25519_digest`` (what ``common.signing`` does: Ed25519 over the SHA-256 digest of the
message, the digest included in the time), ``ed25519_whole`` (Ed25519 over the whole
message, for comparison) and ``ed25519_reply`` (one latest-weights reply: the digest is
already known, only the small signature is made). Each figure is the median of ``repeats``.

``replies``: what replay's signed replies (``common.signed_replies``) cost, sealing an
encoded reply (its SHA-256 digest, one Ed25519 signature, one copy) and opening it (the
digest and one Ed25519 check, before any parsing): one sample batch of each of
``REPLY_BATCHES`` transitions sampled from synthetic episodes, and one insert ack. Each
figure is the median of ``REPLY_REPEATS``.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from common.batch import batch_to_arrays
from common.goal_graph import default_graph
from common.model import QNetwork
from common.signed_replies import ReplyKind, new_nonce, open_reply, seal_reply
from common.signed_weights import Stamp, new_incarnation, open_weights, seal_weights
from common.signing import Signer, digest
from common.wire import InsertReply, SampleBatch, WeightsMessage, encode
from services.replay.store import ReplayStore
from services.replay.synthetic import synthetic_episode

RUN = "bench"
REPLY_BATCHES = (32, 128)
"""Transitions of each sample batch timed."""
REPLY_REPEATS = 200
STORE_EPISODES = 64


def _median_ms(work: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return round(1000 * statistics.median(times), 3)


def _reply_row(signer: Signer, kind: ReplyKind, body: bytes) -> dict[str, Any]:
    """Bytes, seal and open milliseconds of one reply."""
    nonce = new_nonce()
    sealed = seal_reply(signer, nonce, kind, body)
    return {
        "bytes": len(body),
        "sign_ms": _median_ms(lambda: seal_reply(signer, nonce, kind, body), REPLY_REPEATS),
        "verify_ms": _median_ms(
            lambda: open_reply(signer.verifier, nonce, kind, sealed, len(body)), REPLY_REPEATS
        ),
    }


def _reply_rows(signer: Signer) -> dict[str, Any]:
    """The cost of each signed reply timed: sample batches and an insert ack."""
    graph, rng = default_graph(), np.random.default_rng(0)
    store = ReplayStore(STORE_EPISODES, graph, seed=0)
    for _ in range(STORE_EPISODES):
        store.add(synthetic_episode(rng, graph, int(rng.integers(1, 26))))
    rows = {
        f"sample_batch_{n}": _reply_row(
            signer, SampleBatch, encode(SampleBatch(0, batch_to_arrays(store.sample(n))))
        )
        for n in REPLY_BATCHES
    }
    rows["insert_ack"] = _reply_row(signer, InsertReply, encode(InsertReply("stored", 10, 1, 0.0)))
    return rows


def run_signatures_bench(width: float = 1.0, repeats: int = 5) -> dict[str, Any]:
    """Sign and verify milliseconds of each scheme for one weights message of ``width``, and
    of replay's signed replies."""
    if repeats < 1:
        raise ValueError("repeats must be at least 1")
    net = QNetwork(default_graph().state_size, width, 0.04)
    body = encode(WeightsMessage.from_state_dict(net.state_dict(), 1, 1))
    secret, signer = os.urandom(32), Signer.generate(RUN)
    verifier, stamp = signer.verifier, Stamp(new_incarnation(), 1)

    def mac() -> bytes:
        return hmac.new(secret, body, hashlib.sha256).digest()

    tag = mac()
    sealed = seal_weights(signer, stamp, digest(body), body)
    whole = signer.private.sign(body)
    body_digest = digest(body)
    rows = {
        "hmac_sha256": (mac, lambda: hmac.compare_digest(tag, mac())),
        "ed25519_digest": (
            lambda: seal_weights(signer, stamp, digest(body), body),
            lambda: open_weights(verifier, sealed),
        ),
        "ed25519_whole": (
            lambda: signer.private.sign(body),
            lambda: verifier.public.verify(whole, body),
        ),
        "ed25519_reply": (lambda: signer.signature(b"reply", stamp.pack(), body_digest), None),
    }
    result: dict[str, Any] = {"width": width, "message_bytes": len(body), "repeats": repeats}
    for name, (sign, verify) in rows.items():
        result[name] = {"sign_ms": _median_ms(sign, repeats)}
        if verify is not None:
            result[name]["verify_ms"] = _median_ms(verify, repeats)
    result["replies"] = _reply_rows(signer)
    return result
