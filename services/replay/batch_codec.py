"""A sampled Batch as the named arrays of a SampleBatch message, and back, validated.

The arrays are the fields of ``services.replay.store.Batch`` under the same names. The
receiving side checks every name, dtype and shape and the value ranges the learner
indexes with (actions inside the heightmap, reward bits 0/1, finite encodings), so a
forged batch is refused with a message naming the field instead of failing in an update.
"""

from __future__ import annotations

from dataclasses import fields

import numpy as np

from common.episode import HEIGHTMAP_SIZE, IN_HAND_SIZE
from services.replay.store import Batch

BATCH_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(Batch))


def _spec(state_size: int) -> dict[str, tuple[np.dtype, tuple[int, ...]]]:
    """dtype and trailing shape of every field."""
    hm = (np.dtype(np.uint8), (HEIGHTMAP_SIZE, HEIGHTMAP_SIZE))
    ih = (np.dtype(np.uint8), (IN_HAND_SIZE, IN_HAND_SIZE))
    flag = (np.dtype(np.bool_), ())
    sg = (np.dtype(np.float32), (2 * state_size,))
    return {
        "heightmap": hm,
        "in_hand": ih,
        "holding": flag,
        "state_goal": sg,
        "action": (np.dtype(np.int64), (2,)),
        "reward": (np.dtype(np.float32), ()),
        "next_heightmap": hm,
        "next_in_hand": ih,
        "next_holding": flag,
        "next_state_goal": sg,
    }


def batch_to_arrays(batch: Batch) -> dict[str, np.ndarray]:
    """The arrays of a Batch by field name (no copies)."""
    return {name: getattr(batch, name) for name in BATCH_FIELDS}


def batch_from_arrays(arrays: dict[str, np.ndarray], state_size: int) -> Batch:
    """A Batch from a SampleBatch's arrays; raises ValueError naming the first bad field."""
    missing = [name for name in BATCH_FIELDS if name not in arrays]
    if missing:
        raise ValueError(f"batch lacks array {missing[0]!r}")
    extra = sorted(set(arrays) - set(BATCH_FIELDS))
    if extra:
        raise ValueError(f"batch holds unknown array {extra[0]!r}")
    size = arrays["reward"].shape[0] if arrays["reward"].ndim == 1 else -1
    if size < 1:
        raise ValueError(
            f"batch 'reward' must have shape (B,) with B >= 1, got {arrays['reward'].shape}"
        )
    for name, (dtype, trailing) in _spec(state_size).items():
        arr = arrays[name]
        if arr.dtype != dtype:
            raise ValueError(f"batch {name!r} has dtype {arr.dtype}, expected {dtype}")
        if arr.shape != (size, *trailing):
            raise ValueError(f"batch {name!r} has shape {arr.shape}, expected {(size, *trailing)}")
    action = arrays["action"]
    if action.min() < 0 or action.max() >= HEIGHTMAP_SIZE:
        raise ValueError(f"batch 'action' holds a pixel outside 0..{HEIGHTMAP_SIZE - 1}")
    if not np.isin(arrays["reward"], (0.0, 1.0)).all():
        raise ValueError("batch 'reward' holds values other than 0 and 1")
    for name in ("state_goal", "next_state_goal"):
        if not np.isfinite(arrays[name]).all():
            raise ValueError(f"batch {name!r} holds non-finite values")
    return Batch(**{name: arrays[name] for name in BATCH_FIELDS})
