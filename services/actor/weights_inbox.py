"""Weights handed from the Zenoh callback thread to the acting loop, after the integrity checks.

Every payload, from the ``keys.weights`` subscriber or a ``keys.weights_latest`` reply, goes
through ``offer``, which keeps it only if, in this order (the first failure is the reason it is
rejected for, one of ``REJECT_REASONS``):

1. it is at most ``max_bytes`` (plus the envelope) long (``malformed``);
2. it is sealed with the learner's private key (``signed_weights``): checked against the
   learner's public key before the body is parsed, so unsigned or forged bytes, or bytes
   signed with any other key, cost one digest and one Ed25519 check and nothing is
   decompressed (``unauthenticated``);
3. its stamp names the current incarnation of the learner. A reply carrying a nonce of
   ours (``ask``; each is taken once) is fresh, so its incarnation becomes the current one
   (``unknown_nonce`` for a nonce we did not ask with or already took: a recorded reply).
   A broadcast must be of the current incarnation: one of an incarnation replaced since is
   a replay (``stale_incarnation``); one of an incarnation not yet confirmed by a fresh
   reply, as after a learner restart or before the first reply, is dropped without counting
   (the learner's own broadcasts do that) and sets ``wants_confirmation``, so that the actor
   asks and takes the weights from the reply;
4. its body decodes as a WeightsMessage within ``max_bytes``, of the stamp's version
   (``malformed``);
5. its version moves the incarnation's sequence forward: above every version accepted so
   far (``stale_version``; the accepted version itself again, as the subscriber and a
   ``weights_latest`` reply both deliver it, is dropped without counting). A new
   incarnation starts a new sequence;
6. its tensors are exactly the network's, by name and shape (``shape``);
7. every tensor is finite (``non_finite``).

The acting loop takes the pending message between actions and copies it into its network.
Only a reference crosses the lock, so neither side waits on the other's work. The newest
accepted version, against which the actor's policy lag is measured, only ever comes from a
message that passed every check.
"""

from __future__ import annotations

import secrets
import threading
from collections import OrderedDict, deque
from collections.abc import Callable, Mapping

import numpy as np

from common.metrics import WEIGHTS_REJECT_REASONS as REJECT_REASONS
from common.signed_weights import BROADCAST, OVERHEAD, Stamp, open_weights
from common.signing import NONCE_BYTES, Unauthenticated, Verifier
from common.wire import WeightsMessage, WireError, decode

__all__ = ["REJECT_REASONS", "WeightsInbox", "WeightsRejected"]

MAX_NONCES = 8
"""Nonces of unanswered queries kept (the oldest is forgotten first)."""
MAX_REPLACED = 64
"""Replaced incarnations remembered."""


class WeightsRejected(Exception):
    """A payload that fails a check; ``reason`` is one of REJECT_REASONS."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail)
        self.reason = reason


class WeightsInbox:
    """The newest accepted weights not yet applied, the newest version accepted, and the
    learner incarnation they belong to."""

    def __init__(
        self,
        shapes: Mapping[str, tuple[int, ...]],
        max_bytes: int,
        key: Verifier,
        on_reject: Callable[[str, str], None],
    ) -> None:
        self._shapes = dict(shapes)
        self._max_bytes = max_bytes
        self._key = key
        self._on_reject = on_reject
        self._lock = threading.Lock()
        self._pending: WeightsMessage | None = None
        self._newest = -1
        self._current: bytes | None = None
        self._replaced: deque[bytes] = deque(maxlen=MAX_REPLACED)
        self._nonces: OrderedDict[bytes, None] = OrderedDict()
        self._wants_confirmation = True

    @property
    def incarnation(self) -> bytes | None:
        """The learner incarnation last confirmed by a fresh reply (None before any)."""
        with self._lock:
            return self._current

    @property
    def wants_confirmation(self) -> bool:
        """Whether a broadcast of an unconfirmed incarnation came since the last ``ask``."""
        with self._lock:
            return self._wants_confirmation

    def ask(self) -> bytes:
        """A new nonce for a ``weights_latest`` query, remembered until its reply comes."""
        nonce = secrets.token_bytes(NONCE_BYTES)
        with self._lock:
            self._nonces[nonce] = None
            while len(self._nonces) > MAX_NONCES:
                self._nonces.popitem(last=False)
            self._wants_confirmation = False
        return nonce

    @property
    def newest_version(self) -> int:
        """The highest version accepted so far (-1 before any): authenticated and valid."""
        with self._lock:
            return self._newest

    def offer(self, payload: bytes) -> bool:
        """Keep ``payload`` if it passes every check; otherwise report ``(reason, detail)`` to
        ``on_reject`` and drop it. True when kept."""
        try:
            checked = self._check(payload)
            if checked is None:
                return False
            stamp, msg = checked
            with self._lock:
                if stamp.incarnation != self._current:
                    if stamp.nonce == BROADCAST:  # a fresh reply replaced it since the check
                        raise WeightsRejected("stale_incarnation", self._replayed(stamp))
                    if self._current is not None:
                        self._replaced.append(self._current)
                    self._current, self._newest = stamp.incarnation, -1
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

    def _check(self, payload: bytes) -> tuple[Stamp, WeightsMessage] | None:
        """The stamp and message if they pass every check, None for the accepted version
        again or a broadcast of an unconfirmed incarnation."""
        if len(payload) > self._max_bytes + OVERHEAD:
            raise WeightsRejected(
                "malformed", f"weights payload of {len(payload)} bytes exceeds {self._max_bytes}"
            )
        try:
            stamp, body = open_weights(self._key, payload)
        except Unauthenticated as exc:
            raise WeightsRejected("unauthenticated", f"weights rejected: {exc}") from None
        fresh = self._check_incarnation(stamp)
        if fresh is None:
            return None
        try:
            msg = decode(body, max_bytes=self._max_bytes, expect=WeightsMessage)
        except WireError as exc:
            raise WeightsRejected("malformed", str(exc)) from None
        if msg.version != stamp.version:
            raise WeightsRejected(
                "malformed", f"weights version {msg.version} signed as {stamp.version}"
            )
        if not fresh:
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
        return stamp, msg

    def _check_incarnation(self, stamp: Stamp) -> bool | None:
        """Whether the stamp is a fresh reply (its nonce taken), None for a broadcast of an
        unconfirmed incarnation; raises WeightsRejected for a broadcast of a replaced
        incarnation, or a nonce not ours."""
        with self._lock:
            if stamp.nonce != BROADCAST:
                if self._nonces.pop(stamp.nonce, False) is False:
                    raise WeightsRejected(
                        "unknown_nonce", "weights reply to a query this actor did not make"
                    )
                return True
            if stamp.incarnation == self._current:
                return False
            if stamp.incarnation in self._replaced:
                raise WeightsRejected("stale_incarnation", self._replayed(stamp))
            self._wants_confirmation = True
            return None

    def _replayed(self, stamp: Stamp) -> str:
        return (
            f"weights version {stamp.version} of learner incarnation "
            f"{stamp.incarnation.hex()[:8]}, replaced since"
        )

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
