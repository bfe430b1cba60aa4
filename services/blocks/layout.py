"""Seeded spawn positions for a reset: the goal's blocks off the platform, apart, axis-aligned.

Blocks stand upright with yaw 0 (the action space has no rotation, so a brick or roof
must start with its long axis along y to be placeable on the platform). A block's
footprint lies inside the workspace shrunk by ``SPAWN_MARGIN`` and at least
``min_gap`` from the platform and from every other block's footprint (gaps between
axis-aligned bounding boxes). Larger blocks are placed first by rejection sampling;
a layout that cannot be completed is restarted, and ``LayoutError`` is raised after
``RESTARTS`` attempts.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from services.blocks import geometry as g

SPAWN_MARGIN = 0.01
TRIES_PER_BLOCK = 200
RESTARTS = 50


class LayoutError(RuntimeError):
    """No spawn layout was found for the requested blocks."""


def _gap(c1: np.ndarray, h1: np.ndarray, c2: np.ndarray, h2: np.ndarray) -> float:
    """Gap between two axis-aligned rectangles (centre, half size); negative when they overlap."""
    return float(np.max(np.abs(c1 - c2) - h1 - h2))


def spawn_layout(kinds: Sequence[str], rng: np.random.Generator, min_gap: float) -> np.ndarray:
    """Centres (N, 2) in metres for blocks of ``kinds``, in the order given."""
    if min_gap < 0:
        raise ValueError(f"min_gap must be >= 0, got {min_gap}")
    halves = [np.array(g.shape(k).size[:2]) / 2 for k in kinds]
    order = sorted(range(len(kinds)), key=lambda i: -float(np.prod(halves[i])))
    platform_c = np.array(g.PLATFORM_CENTER)
    platform_h = np.array(g.PLATFORM_HALF[:2])
    lo = np.array([g.WORKSPACE_X[0], g.WORKSPACE_Y[0]]) + SPAWN_MARGIN
    hi = np.array([g.WORKSPACE_X[1], g.WORKSPACE_Y[1]]) - SPAWN_MARGIN
    for _ in range(RESTARTS):
        centres: dict[int, np.ndarray] = {}
        for i in order:
            h = halves[i]
            for _ in range(TRIES_PER_BLOCK):
                c = rng.uniform(lo + h, hi - h)
                if _gap(c, h, platform_c, platform_h) < min_gap:
                    continue
                if all(_gap(c, h, centres[j], halves[j]) >= min_gap for j in centres):
                    centres[i] = c
                    break
            else:
                break
        if len(centres) == len(kinds):
            return np.array([centres[i] for i in range(len(kinds))]).reshape(len(kinds), 2)
    raise LayoutError(
        f"no spawn layout for {len(kinds)} blocks {sorted(set(kinds))} with gap {min_gap}"
    )
