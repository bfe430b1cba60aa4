"""Observations and episodes: the records actors produce and replay stores.

Images travel and are stored as uint8: the heightmap over 0..``model.heightmap_max_m``
metres (by default the reference's range for the run's max height,
``reference_heightmap_max_m``), the in-hand image over 0..IN_HAND_MAX_M metres. An
episode of T steps holds T+1 observations (the first after reset, one after each
action) with the abstract state of each, and T actions with the subgoal pursued at
each step. Rewards are not stored: they follow from the abstract state reached and
whatever goal the step is labelled with (the subgoal for the method, the end goal for
UVFA), see ``reached``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

HEIGHTMAP_SIZE = 90
IN_HAND_SIZE = 24
IN_HAND_MAX_M = 0.03
PLATFORM_TOP_M = 0.01
BLOCK_SIZE_M = 0.03


def reference_heightmap_max_m(max_height: int) -> float:
    """The reference's heightmap range for goals of ``max_height`` layers: the platform
    top plus one block per layer (0.04 m at height 1, 0.16 m at height 5)."""
    if max_height < 1:
        raise ValueError(f"max_height must be >= 1, got {max_height}")
    return PLATFORM_TOP_M + BLOCK_SIZE_M * max_height


def check_heightmap_range(heightmap_max_m: float, max_height: int) -> None:
    """Raise ValueError when heightmaps over 0..``heightmap_max_m`` cannot show goals of
    ``max_height`` layers (their top would be clipped)."""
    needed = reference_heightmap_max_m(max_height)
    if heightmap_max_m < needed - 1e-9:
        raise ValueError(
            f"the heightmap range is 0..{heightmap_max_m:g} m, but goals of height "
            f"{max_height} need 0..{needed:g} m: their top layer would be clipped"
        )


def max_episode_steps(subgoal_max_steps: int, max_height: int) -> int:
    """The episode limit of docs/reference.md: (m + 1) * H actions."""
    return (subgoal_max_steps + 1) * max_height


MAX_META_ENTRIES = 8
"""Most counters an episode's ``meta`` may hold (replay keeps every stored episode's)."""
MAX_META_KEY_LEN = 32
"""Longest name of a ``meta`` counter."""


def quantize(depth_m: np.ndarray, max_m: float, dtype: type = np.uint8) -> np.ndarray:
    """Metres to an unsigned integer ``dtype`` (uint8 unless given) over 0..max_m (clipped)."""
    levels = float(np.iinfo(dtype).max)
    scaled = np.clip(np.asarray(depth_m, dtype=np.float32) / max_m, 0.0, 1.0) * levels
    return np.rint(scaled).astype(dtype)


def dequantize(image: np.ndarray, max_m: float) -> np.ndarray:
    """uint8 back to metres (float32)."""
    return np.asarray(image, dtype=np.float32) * np.float32(max_m / 255.0)


@dataclass
class Observation:
    """What the policy sees: heightmap and in-hand image in metres, and the holding flag."""

    heightmap: np.ndarray
    in_hand: np.ndarray
    holding: bool


@dataclass
class Episode:
    """A finished episode (or chunk) in compact storage form.

    Per observation (T+1): ``heightmaps`` uint8 (T+1, 90, 90), ``in_hands`` uint8
    (T+1, 24, 24), ``holding`` bool, ``structures`` int16 (abstract structure index),
    ``flags`` bool (clutter), ``left_workspace`` bool (a block left the workspace).
    Per step (T): ``actions`` int16 (T, 2) as pixel (x, y), ``subgoals`` int16.
    """

    end_goal: int
    heightmaps: np.ndarray
    in_hands: np.ndarray
    holding: np.ndarray
    structures: np.ndarray
    flags: np.ndarray
    left_workspace: np.ndarray
    actions: np.ndarray
    subgoals: np.ndarray
    meta: dict[str, int] = field(default_factory=dict)
    """Free-form counters (at most ``MAX_META_ENTRIES``, names of ``MAX_META_KEY_LEN``)."""

    FIELDS = {
        "heightmaps": (np.uint8, (HEIGHTMAP_SIZE, HEIGHTMAP_SIZE), 1),
        "in_hands": (np.uint8, (IN_HAND_SIZE, IN_HAND_SIZE), 1),
        "holding": (np.bool_, (), 1),
        "structures": (np.int16, (), 1),
        "flags": (np.bool_, (), 1),
        "left_workspace": (np.bool_, (), 1),
        "actions": (np.int16, (2,), 0),
        "subgoals": (np.int16, (), 0),
    }
    """Array fields: dtype, trailing shape, and 1 for per-observation (T+1) or 0 per-step (T)."""

    @property
    def num_steps(self) -> int:
        """T, the number of actions taken."""
        return int(self.actions.shape[0])

    def validate(self) -> None:
        """Raise ValueError naming the first field whose dtype or shape is wrong, or a
        ``meta`` beyond its bounds."""
        if len(self.meta) > MAX_META_ENTRIES:
            raise ValueError(
                f"episode meta holds {len(self.meta)} entries, at most {MAX_META_ENTRIES}"
            )
        for key in self.meta:
            if len(key) > MAX_META_KEY_LEN:
                raise ValueError(
                    f"episode meta key of {len(key)} characters, at most {MAX_META_KEY_LEN}"
                )
        steps = self.num_steps
        for name, (dtype, trailing, per_obs) in self.FIELDS.items():
            arr = getattr(self, name)
            if not isinstance(arr, np.ndarray):
                raise ValueError(f"episode field {name!r} is not an array")
            if arr.dtype != dtype:
                raise ValueError(f"episode field {name!r} has dtype {arr.dtype}, expected {dtype}")
            want = (steps + per_obs, *trailing)
            if arr.shape != want:
                raise ValueError(f"episode field {name!r} has shape {arr.shape}, expected {want}")

    def reached(self, goals: np.ndarray) -> np.ndarray:
        """Reward bits R_t for steps labelled with ``goals`` (T,): the state after step t is
        the goal, unflagged, with an empty hand and nothing out of the workspace."""
        nxt = slice(1, None)
        return (
            (self.structures[nxt] == goals)
            & ~self.flags[nxt]
            & ~self.holding[nxt]
            & ~self.left_workspace[nxt]
        )

    def success(self) -> bool:
        """Success of the episode: the final state is the end goal."""
        return bool(
            self.structures[-1] == self.end_goal
            and not self.flags[-1]
            and not self.holding[-1]
            and not self.left_workspace[-1]
        )


def episode_array_bytes(steps: int) -> int:
    """Bytes the arrays of an episode of ``steps`` actions hold, decompressed."""
    return sum(
        np.dtype(dtype).itemsize * math.prod(trailing) * (steps + per_obs)
        for dtype, trailing, per_obs in Episode.FIELDS.values()
    )
