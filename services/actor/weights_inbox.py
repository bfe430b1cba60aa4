"""Weights handed from the Zenoh callback thread to the acting loop.

The callback decodes and checks each WeightsMessage (the costly part: decompressing the
tensors) and keeps it only if its version is newer than every version seen so far; the
acting loop takes the pending message between actions and copies it into its network.
Only a reference crosses the lock, so neither side waits on the other's work.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping

from common.wire import WeightsMessage, WireError, decode


class WeightsInbox:
    """The newest decoded weights not yet applied, and the newest version seen."""

    def __init__(
        self,
        shapes: Mapping[str, tuple[int, ...]],
        max_bytes: int,
        on_malformed: Callable[[str], None],
    ) -> None:
        self._shapes = dict(shapes)
        self._max_bytes = max_bytes
        self._on_malformed = on_malformed
        self._lock = threading.Lock()
        self._pending: WeightsMessage | None = None
        self._newest = -1

    @property
    def newest_version(self) -> int:
        """The highest version accepted so far (-1 before any)."""
        with self._lock:
            return self._newest

    def offer(self, payload: bytes) -> bool:
        """Decode ``payload``; keep it if it is valid weights for this network and newer than
        anything seen. Malformed input is reported to ``on_malformed`` and dropped."""
        try:
            msg = decode(payload, max_bytes=self._max_bytes, expect=WeightsMessage)
            self._check_shapes(msg)
        except WireError as exc:
            self._on_malformed(str(exc))
            return False
        with self._lock:
            if msg.version <= self._newest:
                return False
            self._pending, self._newest = msg, msg.version
            return True

    def take(self) -> WeightsMessage | None:
        """The pending weights (then cleared), or None if nothing newer arrived."""
        with self._lock:
            msg, self._pending = self._pending, None
            return msg

    def _check_shapes(self, msg: WeightsMessage) -> None:
        if set(msg.tensors) != set(self._shapes):
            missing = sorted(set(self._shapes) - set(msg.tensors))
            extra = sorted(set(msg.tensors) - set(self._shapes))
            raise WireError(
                f"weights version {msg.version} do not fit the network: "
                f"missing {missing[:3]}, unexpected {extra[:3]}"
            )
        for name, arr in msg.tensors.items():
            if tuple(arr.shape) != self._shapes[name]:
                raise WireError(
                    f"weights tensor {name!r} has shape {tuple(arr.shape)}, "
                    f"the network needs {self._shapes[name]}"
                )
