"""Dynamic batching: queued requests gathered into one forward pass with a bounded wait."""

from __future__ import annotations

import queue
import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def gather(
    source: queue.Queue[T],
    first: T,
    size: Callable[[T], int],
    max_size: int,
    wait_s: float,
) -> tuple[list[T], T | None]:
    """``first`` and the requests ``source`` yields within ``wait_s`` of now (once that has
    passed, only those already queued), at most ``max_size`` observations in all, each
    request being ``size`` observations: (the batch, the request that would have overflowed
    it, or None)."""
    batch, total = [first], size(first)
    deadline = time.monotonic() + wait_s
    while total < max_size:
        left = deadline - time.monotonic()
        try:
            item = source.get(timeout=left) if left > 0 else source.get_nowait()
        except queue.Empty:
            break
        if total + size(item) > max_size:
            return batch, item
        batch.append(item)
        total += size(item)
    return batch, None
