"""The actor's side of the insert protocol: a bounded buffer of episodes and the thread
that sends them to replay until each one is confirmed.

Protocol (see ``services.replay``): the actor sends one encoded EpisodeMessage as the
payload of a query on ``keys.episodes``. Replay answers ``{"ok": true, ...}`` once the
episode is stored, ``{"ok": false, "reason": "rate_limited", "retry_after_s": s}`` when
the samples-per-insert limiter refuses it (not stored), or an error reply for a payload
it cannot decode (``malformed ...``). ``{"ok": false, "reason": "busy", ...}`` (ingest
queue full) is treated like a rate limit, and any other error reply (an internal error
such as a failed disk write) like no answer: the episode is kept and resent. Delivery is
at least once: an episode leaves the buffer only when replay stores it or calls it
malformed, so a confirmation lost to a timeout means a resend.

The buffer holds at most ``MAX_BUFFERED_EPISODES``; when it is full the acting loop
blocks in ``Outbox.put`` until replay confirms something, so an actor whose replay is
away (or rate-limits it) stops acting instead of growing without bound.
"""

from __future__ import annotations

import json
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

MAX_BUFFERED_EPISODES = 64
"""Unconfirmed episodes an actor keeps before it stops acting."""
RETRY_MIN_S = 0.1
RETRY_MAX_S = 2.0
"""Backoff bounds between resends when replay does not answer."""
RATE_LIMIT_MAX_WAIT_S = 5.0
"""Cap on a ``retry_after_s`` hint, so a bad hint cannot park the actor."""

Status = Literal["stored", "refused", "rejected", "unanswered", "bad_reply"]
RETRY_REASONS = ("rate_limited", "busy")
"""Refusals after which replay wants the same episode again later."""


@dataclass(frozen=True)
class InsertResult:
    """What replay said about one insert."""

    status: Status
    retry_after_s: float = 0.0
    detail: str = ""


def parse_insert_reply(payload: bytes) -> InsertResult:
    """Interpret replay's JSON answer; anything off-protocol is a ``bad_reply`` naming why."""
    try:
        doc = json.loads(payload)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        return InsertResult("bad_reply", detail=f"insert reply is not JSON: {exc}")
    if not isinstance(doc, dict) or not isinstance(doc.get("ok"), bool):
        return InsertResult("bad_reply", detail=f"insert reply lacks a boolean 'ok': {doc!r:.80}")
    if doc["ok"]:
        return InsertResult("stored")
    reason = doc.get("reason")
    if reason not in RETRY_REASONS:
        return InsertResult("bad_reply", detail=f"unknown refusal reason {reason!r}")
    wait = doc.get("retry_after_s", RETRY_MIN_S)
    if isinstance(wait, bool) or not isinstance(wait, int | float) or not wait >= 0:
        return InsertResult("bad_reply", detail=f"bad retry_after_s {wait!r}")
    return InsertResult("refused", min(float(wait), RATE_LIMIT_MAX_WAIT_S), reason)


def parse_insert_error(text: str) -> InsertResult:
    """Interpret an error reply: ``malformed ...`` rejects the episode for good, anything
    else (an internal error) asks for a resend."""
    if text.startswith("malformed"):
        return InsertResult("rejected", detail=text)
    return InsertResult("unanswered", detail=text)


class Outbox:
    """Bounded FIFO of encoded episodes waiting for replay's confirmation (thread-safe)."""

    def __init__(self, capacity: int = MAX_BUFFERED_EPISODES) -> None:
        if capacity < 1:
            raise ValueError(f"outbox capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._items: deque[bytes] = deque()
        self._cond = threading.Condition()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)

    def put(self, payload: bytes, stop: threading.Event, poll_s: float = 0.1) -> bool:
        """Append ``payload``, waiting while the buffer is full; False if ``stop`` was set
        before there was room (the payload is then not buffered)."""
        with self._cond:
            while len(self._items) >= self.capacity:
                if stop.is_set():
                    return False
                self._cond.wait(poll_s)
            self._items.append(payload)
            self._cond.notify_all()
            return True

    def oldest(self, timeout: float) -> bytes | None:
        """The oldest payload (left in place), or None if none arrives within ``timeout``."""
        with self._cond:
            if not self._items:
                self._cond.wait(timeout)
            return self._items[0] if self._items else None

    def pop(self) -> None:
        """Drop the oldest payload (confirmed or rejected by replay)."""
        with self._cond:
            self._items.popleft()
            self._cond.notify_all()

    def wait_empty(self, timeout: float) -> bool:
        """Wait up to ``timeout`` seconds for every payload to be confirmed; True if empty."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._items, timeout)


class InsertSender(threading.Thread):
    """Sends the outbox's oldest episode until replay confirms it, in order, one at a time.

    ``send`` performs one insert and reports what replay said; ``on_result`` sees every
    result (for metrics). Stored and rejected episodes leave the outbox; refused ones
    wait the hinted time, unanswered ones (or bad replies) back off exponentially.
    """

    def __init__(
        self,
        outbox: Outbox,
        send: Callable[[bytes], InsertResult],
        on_result: Callable[[InsertResult], None] | None = None,
    ) -> None:
        super().__init__(name="insert-sender", daemon=True)
        self.outbox, self.send, self.on_result = outbox, send, on_result
        self.stopping = threading.Event()

    def run(self) -> None:
        backoff = RETRY_MIN_S
        while not self.stopping.is_set():
            payload = self.outbox.oldest(timeout=0.1)
            if payload is None:
                continue
            result = self.send(payload)
            if self.on_result is not None:
                self.on_result(result)
            if result.status in ("stored", "rejected"):
                self.outbox.pop()
                backoff = RETRY_MIN_S
            elif result.status == "refused":
                self.stopping.wait(result.retry_after_s)
                backoff = RETRY_MIN_S
            else:
                self.stopping.wait(backoff)
                backoff = min(2 * backoff, RETRY_MAX_S)

    def stop(self, timeout: float = 5.0) -> None:
        """Ask the thread to finish after the current insert and wait for it."""
        self.stopping.set()
        self.join(timeout)
