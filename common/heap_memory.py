"""Keeping freed memory in the process, for torch's CPU tensors.

By default glibc serves a large block (above its mmap threshold, which grows to at most
32 MiB) with a fresh ``mmap`` and unmaps it when it is freed. A learner update allocates
and frees activations of several MiB each, dozens of times, so every update page-faults
much of its working set in again (about 150k minor faults per update at width 1, batch
32, fp32). ``keep_freed_memory()`` makes glibc serve every block from the heap and never
trim it, so freed activations are reused and the process holds its peak memory from then
on. The maths is untouched. It is process-wide and cannot be undone; on a C library other
than glibc it does nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD = -1
M_MMAP_MAX = -4
NEVER = 2**31 - 1

_kept = False


def keep_freed_memory() -> bool:
    """Serve every allocation from the heap and never give freed memory back (glibc's
    ``mallopt``); returns whether that is now in force (False without glibc)."""
    global _kept
    if _kept:
        return True
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt if name else None
    except (OSError, AttributeError):
        mallopt = None
    if mallopt is None:
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    _kept = mallopt(M_MMAP_MAX, 0) == 1 and mallopt(M_TRIM_THRESHOLD, NEVER) == 1
    return _kept
