"""What signing and verifying one weights message costs: Ed25519 against HMAC-SHA256.

The message is the encoded WeightsMessage of a freshly initialised network of the given
width (width 1: about 41 MB). Rows: ``hmac_sha256`` (the shared-secret scheme of old),
``ed25519_digest`` (what ``common.signing`` does: Ed25519 over the SHA-256 digest of the
message, the digest included in the time), ``ed25519_whole`` (Ed25519 over the whole
message, for comparison) and ``ed25519_reply`` (one latest-weights reply: the digest is
already known, only the small signature is made). Each figure is the median of ``repeats``.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import statistics
import time
from collections.abc import Callable
from typing import Any

from common.goal_graph import default_graph
from common.model import QNetwork
from common.signed_weights import Stamp, new_incarnation, open_weights, seal_weights
from common.signing import Signer, digest
from common.wire import WeightsMessage, encode

RUN = "bench"


def _median_ms(work: Callable[[], object], repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        work()
        times.append(time.perf_counter() - start)
    return round(1000 * statistics.median(times), 3)


def run_signatures_bench(width: float = 1.0, repeats: int = 5) -> dict[str, Any]:
    """Sign and verify milliseconds of each scheme for one weights message of ``width``."""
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
    return result
