"""Recognising a resent episode: an actor resends when its confirmation is lost.

A resend carries the same episode, so the digest of its canonical encoding identifies
it; actor ids and episode counters do not, since a restarted actor starts its counters
again. The replay service keeps the digests of the most recent episodes it stored
(restored ones included, for a resend that races a replay restart) and answers a
repeat ``duplicate`` (a confirmation) without storing it twice.
"""

from __future__ import annotations

from collections import OrderedDict


class RecentEpisodes:
    """Digests of the last ``capacity`` stored episodes, the oldest forgotten first."""

    def __init__(self, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"dedup window must hold >= 1 episode, got {capacity}")
        self.capacity = capacity
        self._digests: OrderedDict[bytes, None] = OrderedDict()

    def __contains__(self, digest: bytes) -> bool:
        return digest in self._digests

    def __len__(self) -> int:
        return len(self._digests)

    def remember(self, digest: bytes) -> None:
        """Record the digest of a stored episode."""
        self._digests[digest] = None
        self._digests.move_to_end(digest)
        while len(self._digests) > self.capacity:
            self._digests.popitem(last=False)
