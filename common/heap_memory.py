"""Keeping freed memory in the process, for torch's CPU tensors.

By default glibc serves a large block (above its mmap threshold, which grows to at most
32 MiB) with a fresh ``mmap`` and unmaps it when it is freed. A learner update allocates
and frees activations of several MiB each, dozens of times, so every update page-faults
much of its working set in again (about 150k minor faults per update at width 1, batch
32, fp32). ``keep_freed_memory()`` turns glibc's mmap path off and its trimming (below
2 GiB free at the top of the heap) off, so the main heap serves those blocks and freed
activations are reused; the process then holds its peak memory. Thread arenas still live
in mmap'd 64 MiB sub-heaps and map blocks larger than that directly. The maths is
untouched. The setting is process-wide (in ``gspl train`` it covers the actors, replay
and evaluation in the same process) and cannot be undone; without glibc it does nothing.
"""

from __future__ import annotations

import ctypes

M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
LARGEST_TRIM_THRESHOLD = 2**31 - 1  # mallopt takes an int

_kept = False


def keep_freed_memory() -> bool:
    """Serve large blocks from the heap and keep what is freed (glibc's ``mallopt``);
    returns whether that is now in force (False without glibc)."""
    global _kept
    if not _kept:
        mallopt = getattr(ctypes.CDLL(None), "mallopt", None)
        if mallopt is None:
            return False
        mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
        _kept = (
            mallopt(M_MMAP_MAX, 0) == 1 and mallopt(M_TRIM_THRESHOLD, LARGEST_TRIM_THRESHOLD) == 1
        )
    return _kept
