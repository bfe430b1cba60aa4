"""A sampled batch: the record replay hands the learner, on a device and on the wire.

``Batch`` holds numpy arrays (images uint8), ``TensorBatch`` the same on a torch device
(images in metres). On the wire a Batch travels as the named arrays of a SampleBatch
message; the receiving side checks every name, dtype and shape and the value ranges the
learner indexes with (actions inside the heightmap, finite bounded rewards, finite encodings),
so a forged batch is refused with a message naming the field instead of failing in an
update.

A method with a meta-controller (h-DQN) adds a ``MetaBatch`` of subgoal choices, one per
sampled episode, travelling as the ``meta_*`` arrays of the same message; its actions are
checked against the meta-controller's output count.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch

from common.episode import HEIGHTMAP_SIZE, IN_HAND_MAX_M, IN_HAND_SIZE, dequantize

MAX_ABS_REWARD = 100.0
"""The largest |reward| a batch may carry (the shaped reward's path index stays far below)."""


@dataclass
class MetaBatch:
    """Sampled subgoal choices of a meta-controller (M of them): from the abstract state
    where a subgoal was chosen to the one where its attempt ended."""

    state_goal: np.ndarray  # float32 (M, 2*state_size): encode_pair(state, end goal)
    action: np.ndarray  # int64 (M,) the subgoal's position among the meta-controller's outputs
    reward: np.ndarray  # float32 (M,) in 0..1: the episode's outcome
    done: np.ndarray  # bool (M,) the episode ended there: no bootstrapping
    next_state_goal: np.ndarray  # float32 (M, 2*state_size)


@dataclass
class MetaTensors:
    """A MetaBatch on a device."""

    state_goal: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    done: torch.Tensor
    next_state_goal: torch.Tensor


@dataclass
class Batch:
    """Sampled transitions as numpy arrays (B = batch size); images stay uint8."""

    heightmap: np.ndarray  # uint8 (B, 90, 90)
    in_hand: np.ndarray  # uint8 (B, 24, 24)
    holding: np.ndarray  # bool (B,)
    state_goal: np.ndarray  # float32 (B, 2*state_size): encode_pair(state_t, label)
    action: np.ndarray  # int64 (B, 2) pixel (x, y)
    reward: np.ndarray  # float32 (B,) the method's reward for step t towards the label
    done: np.ndarray  # bool (B,) the label was reached: no bootstrapping from state_{t+1}
    next_heightmap: np.ndarray
    next_in_hand: np.ndarray
    next_holding: np.ndarray
    next_state_goal: np.ndarray  # encode_pair(state_{t+1}, label)
    meta: MetaBatch | None = None  # the meta-controller's transitions (h-DQN only)


@dataclass
class TensorBatch:
    """A batch on a device: images (B, 1, H, W) float32 in metres, the rest as in Batch."""

    heightmap: torch.Tensor
    in_hand: torch.Tensor
    holding: torch.Tensor
    state_goal: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    done: torch.Tensor
    next_heightmap: torch.Tensor
    next_in_hand: torch.Tensor
    next_holding: torch.Tensor
    next_state_goal: torch.Tensor
    meta: MetaTensors | None = None


def batch_to_tensors(batch: Batch, device: torch.device, heightmap_max_m: float) -> TensorBatch:
    """Dequantize the images to metres (heightmaps stored over 0..``heightmap_max_m``) and
    move every array to ``device``; on CUDA through pinned host memory with non-blocking
    copies (ordered before any kernel of the same stream that reads them)."""
    pinned = device.type == "cuda"

    def plain(a: np.ndarray) -> torch.Tensor:
        host = torch.from_numpy(a)
        return host.pin_memory().to(device, non_blocking=True) if pinned else host.to(device)

    def image(a: np.ndarray, max_m: float) -> torch.Tensor:
        return plain(dequantize(a, max_m)).unsqueeze(1)

    meta = None
    if batch.meta is not None:
        meta = MetaTensors(
            **{f.name: plain(getattr(batch.meta, f.name)) for f in fields(MetaBatch)}
        )
    return TensorBatch(
        heightmap=image(batch.heightmap, heightmap_max_m),
        in_hand=image(batch.in_hand, IN_HAND_MAX_M),
        holding=plain(batch.holding),
        state_goal=plain(batch.state_goal),
        action=plain(batch.action),
        reward=plain(batch.reward),
        done=plain(batch.done),
        next_heightmap=image(batch.next_heightmap, heightmap_max_m),
        next_in_hand=image(batch.next_in_hand, IN_HAND_MAX_M),
        next_holding=plain(batch.next_holding),
        next_state_goal=plain(batch.next_state_goal),
        meta=meta,
    )


BATCH_FIELDS: tuple[str, ...] = tuple(f.name for f in fields(Batch) if f.name != "meta")
META_PREFIX = "meta_"
META_FIELDS: tuple[str, ...] = tuple(META_PREFIX + f.name for f in fields(MetaBatch))
"""The wire names of a MetaBatch's arrays."""


Spec = dict[str, tuple[np.dtype, tuple[int, ...]]]
"""dtype and trailing shape of arrays by name."""


def _spec(state_size: int) -> Spec:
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
        "done": flag,
        "next_heightmap": hm,
        "next_in_hand": ih,
        "next_holding": flag,
        "next_state_goal": sg,
    }


def batch_to_arrays(batch: Batch) -> dict[str, np.ndarray]:
    """The arrays of a Batch by field name, a MetaBatch's prefixed ``meta_`` (no copies)."""
    arrays = {name: getattr(batch, name) for name in BATCH_FIELDS}
    if batch.meta is not None:
        for f in fields(MetaBatch):
            arrays[META_PREFIX + f.name] = getattr(batch.meta, f.name)
    return arrays


def batch_from_arrays(
    arrays: dict[str, np.ndarray], state_size: int, meta_actions: int = 0
) -> Batch:
    """A Batch from a SampleBatch's arrays; raises ValueError naming the first bad field.
    With ``meta_actions`` > 0 the ``meta_*`` arrays must be there, with actions below it;
    without, they must not."""
    expected = BATCH_FIELDS + (META_FIELDS if meta_actions else ())
    missing = [name for name in expected if name not in arrays]
    if missing:
        raise ValueError(f"batch lacks array {missing[0]!r}")
    extra = sorted(set(arrays) - set(expected))
    if extra:
        raise ValueError(f"batch holds unknown array {extra[0]!r}")
    _check_layout(arrays, _spec(state_size), "reward", "B")
    action = arrays["action"]
    if action.min() < 0 or action.max() >= HEIGHTMAP_SIZE:
        raise ValueError(f"batch 'action' holds a pixel outside 0..{HEIGHTMAP_SIZE - 1}")
    reward = arrays["reward"]
    if not (np.isfinite(reward).all() and np.abs(reward).max() <= MAX_ABS_REWARD):
        raise ValueError(f"batch 'reward' holds values outside -{MAX_ABS_REWARD}..{MAX_ABS_REWARD}")
    _check_finite(arrays, ("state_goal", "next_state_goal"))
    meta = _meta_from_arrays(arrays, state_size, meta_actions) if meta_actions else None
    return Batch(**{name: arrays[name] for name in BATCH_FIELDS}, meta=meta)


def _meta_from_arrays(
    arrays: dict[str, np.ndarray], state_size: int, meta_actions: int
) -> MetaBatch:
    """The MetaBatch of a SampleBatch's ``meta_*`` arrays, every value checked."""
    sg = (np.dtype(np.float32), (2 * state_size,))
    spec = {
        "meta_state_goal": sg,
        "meta_action": (np.dtype(np.int64), ()),
        "meta_reward": (np.dtype(np.float32), ()),
        "meta_done": (np.dtype(np.bool_), ()),
        "meta_next_state_goal": sg,
    }
    _check_layout(arrays, spec, "meta_reward", "M")
    action = arrays["meta_action"]
    if action.min() < 0 or action.max() >= meta_actions:
        raise ValueError(f"batch 'meta_action' holds a subgoal outside 0..{meta_actions - 1}")
    reward = arrays["meta_reward"]
    if not (np.isfinite(reward).all() and reward.min() >= 0 and reward.max() <= 1):
        raise ValueError("batch 'meta_reward' holds values outside 0..1")
    _check_finite(arrays, ("meta_state_goal", "meta_next_state_goal"))
    return MetaBatch(**{f.name: arrays[META_PREFIX + f.name] for f in fields(MetaBatch)})


def _check_layout(arrays: dict[str, np.ndarray], spec: Spec, leading: str, rows: str) -> None:
    """Every array of ``spec`` has its dtype and (N, *trailing) shape, N >= 1 being the
    length of the 1-D array ``leading`` (``rows`` names N in the message)."""
    first = arrays[leading]
    size = first.shape[0] if first.ndim == 1 else -1
    if size < 1:
        raise ValueError(
            f"batch {leading!r} must have shape ({rows},) with {rows} >= 1, got {first.shape}"
        )
    for name, (dtype, trailing) in spec.items():
        arr = arrays[name]
        if arr.dtype != dtype:
            raise ValueError(f"batch {name!r} has dtype {arr.dtype}, expected {dtype}")
        if arr.shape != (size, *trailing):
            raise ValueError(f"batch {name!r} has shape {arr.shape}, expected {(size, *trailing)}")


def _check_finite(arrays: dict[str, np.ndarray], names: tuple[str, ...]) -> None:
    for name in names:
        if not np.isfinite(arrays[name]).all():
            raise ValueError(f"batch {name!r} holds non-finite values")
