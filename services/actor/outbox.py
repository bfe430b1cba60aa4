"""The actor's side of the insert protocol: a bounded buffer of episodes and the thread
that sends them to replay until each one is confirmed.

Protocol (see ``services.replay.core``): the actor sends one encoded EpisodeMessage as
the payload of a query on ``keys.episodes``, with a fresh nonce as its attachment; replay
answers with an encoded InsertReply sealed for that nonce (``signed_replies``: the actor
opens it before these functions parse it, and takes any other reply for no answer).
``stored`` and ``duplicate`` (a resend of a stored episode) confirm it; ``rate_limited``
and ``busy`` ask for the same episode again after ``retry_after_s``; ``finished`` means
the run's env-step budget is spent, so the episode is dropped and the actor stops. An
error reply holding a Refusal ``malformed`` rejects the episode for good; any other error
reply (an internal error such as a failed disk write) or no answer means a resend with
backoff.
Delivery is at least once: an episode leaves the buffer only when replay confirms,
rejects or finishes it.

The buffer holds ``capacity`` episodes (the actor's simulator count: one finished episode
each); when it is full the acting loop blocks in ``Outbox.put`` until replay confirms
something. So an actor never acts more than one round of episodes ahead of what replay
has accepted: the samples-per-insert limiter paces acting itself, and the data the
learner sees is never older than that.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

from common.wire import InsertReply, Refusal, WireError, decode

RETRY_MIN_S = 0.1
RETRY_MAX_S = 2.0
"""Backoff bounds between resends when replay does not answer."""
RATE_LIMIT_MAX_WAIT_S = 5.0
"""Cap on a ``retry_after_s`` hint, so a bad hint cannot park the actor."""
MAX_REPLY_BYTES = 4096
"""Largest insert reply accepted."""

Status = Literal["stored", "refused", "finished", "rejected", "unanswered", "bad_reply"]


@dataclass(frozen=True)
class InsertResult:
    """What replay said about one insert (``run_env_steps``: its count, -1 if unknown)."""

    status: Status
    retry_after_s: float = 0.0
    detail: str = ""
    run_env_steps: int = -1


def parse_insert_reply(payload: bytes | memoryview) -> InsertResult:
    """Interpret replay's InsertReply; anything off-protocol is a ``bad_reply`` naming why."""
    try:
        reply = decode(payload, MAX_REPLY_BYTES, expect=InsertReply)
    except WireError as exc:
        return InsertResult("bad_reply", detail=f"bad insert reply: {exc}")
    steps = reply.env_steps
    if reply.status in ("stored", "duplicate"):
        return InsertResult("stored", detail=reply.status, run_env_steps=steps)
    if reply.status == "finished":
        return InsertResult(
            "finished", detail="the run's env-step budget is spent", run_env_steps=steps
        )
    wait = min(reply.retry_after_s, RATE_LIMIT_MAX_WAIT_S)
    return InsertResult("refused", wait, reply.status, run_env_steps=steps)


def parse_insert_error(payload: bytes | memoryview) -> InsertResult:
    """Interpret an error reply (a Refusal): ``malformed`` rejects the episode for good;
    anything else (an internal error, a full queue) asks for a resend, as does an error
    reply that is not a Refusal."""
    try:
        refusal = decode(payload, MAX_REPLY_BYTES, expect=Refusal)
    except WireError as exc:
        return InsertResult("unanswered", detail=f"bad error reply: {exc}")
    detail = f"{refusal.reason}: {refusal.detail}"
    return InsertResult(
        "rejected" if refusal.reason == "malformed" else "unanswered", detail=detail
    )


class Outbox:
    """Bounded FIFO of encoded episodes waiting for replay's confirmation (thread-safe)."""

    def __init__(self, capacity: int) -> None:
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
        self.finished = threading.Event()

    def run(self) -> None:
        backoff = RETRY_MIN_S
        while not self.stopping.is_set():
            payload = self.outbox.oldest(timeout=0.1)
            if payload is None:
                continue
            result = self.send(payload)
            if self.on_result is not None:
                self.on_result(result)
            if result.status in ("stored", "rejected", "finished"):
                self.outbox.pop()
                backoff = RETRY_MIN_S
                if result.status == "finished":
                    self.finished.set()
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
