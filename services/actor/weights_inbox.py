"""Weights handed from the Zenoh callback thread to the acting loop, after the integrity checks.

Every payload, from the ``keys.weights`` subscriber or a ``keys.weights_latest`` reply, goes
through ``offer``, which keeps it only if, in this order (the first failure is the reason it is
rejected for, one of ``REJECT_REASONS``):

1. it is at most ``max_bytes`` (plus the signature) long (``malformed``);
2. it is signed with the run's key (``run_secret``): checked with ``hmac.compare_digest``
   before the body is parsed, so unsigned or forged bytes cost one HMAC and nothing is
   decompressed (``unauthenticated``);
3. its body decodes as a WeightsMessage within ``max_bytes`` (``malformed``);
4. its version moves the learner's sequence forward: above every version accepted so far
   (``stale_version``; the accepted version itself again, as the subscriber and a
   ``weights_latest`` reply both deliver it, is dropped without counting);
5. its tensors are exactly the network's, by name and shape (``shape``);
6. every tensor is finite (``non_finite``).

The acting loop takes the pending message between actions and copies it into its network.
Only a reference crosses the lock, so neither side waits on the other's work. The newest
accepted version, against which the actor's policy lag is measured, only ever comes from a
message that passed all six checks.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping

import numpy as np

from common.metrics import WEIGHTS_REJECT_REASONS as REJECT_REASONS
from common.run_secret import SIGNATURE_OVERHEAD, RunKey, Unauthenticated
from common.wire import WeightsMessage, WireError, decode

__all__ = ["REJECT_REASONS", "WeightsInbox", "WeightsRejected"]


class WeightsRejected(Exception):
    """A payload that fails a check; ``reason`` is one of REJECT_REASONS."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


class WeightsInbox:
    """The newest accepted weights not yet applied, and the newest version accepted."""

    def __init__(
        self,
        shapes: Mapping[str, tuple[int, ...]],
        max_bytes: int,
        key: RunKey,
        on_reject: Callable[[str, str], None],
    ) -> None:
        self._shapes = dict(shapes)
        self._max_bytes = max_bytes
        self._key = key
        self._on_reject = on_reject
        self._lock = threading.Lock()
        self._pending: WeightsMessage | None = None
        self._newest = -1

    @property
    def newest_version(self) -> int:
        """The highest version accepted so far (-1 before any): authenticated and valid."""
        with self._lock:
            return self._newest

    def offer(self, payload: bytes) -> bool:
        """Keep ``payload`` if it passes every check; otherwise report ``(reason, detail)`` to
        ``on_reject`` and drop it. True when kept."""
        try:
            msg = self._check(payload)
            if msg is None:
                return False
            with self._lock:
                if msg.version == self._newest:  # the same weights won the race since
                    return False
                if msg.version < self._newest:  # newer ones won the race since the check
                    raise WeightsRejected("stale_version", self._stale(msg.version))
                self._pending, self._newest = msg, msg.version
            return True
        except WeightsRejected as exc:
            self._on_reject(exc.reason, str(exc))
            return False

    def take(self) -> WeightsMessage | None:
        """The pending weights (then cleared), or None if nothing newer arrived."""
        with self._lock:
            msg, self._pending = self._pending, None
            return msg

    def _check(self, payload: bytes) -> WeightsMessage | None:
        """The message if it passes every check, None for the accepted version again."""
        if len(payload) > self._max_bytes + SIGNATURE_OVERHEAD:
            raise WeightsRejected(
                "malformed", f"weights payload of {len(payload)} bytes exceeds {self._max_bytes}"
            )
        try:
            body = self._key.verify(payload)
        except Unauthenticated as exc:
            raise WeightsRejected("unauthenticated", f"weights rejected: {exc}") from None
        try:
            msg = decode(body, max_bytes=self._max_bytes, expect=WeightsMessage)
        except WireError as exc:
            raise WeightsRejected("malformed", str(exc)) from None
        newest = self.newest_version
        if msg.version == newest:
            return None
        if msg.version < newest:
            raise WeightsRejected("stale_version", self._stale(msg.version))
        self._check_shapes(msg)
        for name, arr in msg.tensors.items():
            if not np.isfinite(arr).all():
                raise WeightsRejected(
                    "non_finite",
                    f"weights version {msg.version}: tensor {name!r} holds NaN or infinity",
                )
        return msg

    def _stale(self, version: int) -> str:
        return f"weights version {version} does not move forward from {self._newest}"

    def _check_shapes(self, msg: WeightsMessage) -> None:
        if set(msg.tensors) != set(self._shapes):
            missing = sorted(set(self._shapes) - set(msg.tensors))
            extra = sorted(set(msg.tensors) - set(self._shapes))
            raise WeightsRejected(
                "shape",
                f"weights version {msg.version} do not fit the network: "
                f"missing {missing[:3]}, unexpected {extra[:3]}",
            )
        for name, arr in msg.tensors.items():
            if tuple(arr.shape) != self._shapes[name]:
                raise WeightsRejected(
                    "shape",
                    f"weights tensor {name!r} has shape {tuple(arr.shape)}, "
                    f"the network needs {self._shapes[name]}",
                )
