"""The abstraction function: true block poses -> (structure index, clutter flag).

Rules (PAPER.md, with the decisions this module takes; distances in metres):

- Only blocks whose xy bounding box overlaps the platform's (by more than ``TOL``
  on both axes) count; every other block is supply and is ignored.
- A counted block must lie on the platform: its xy bounding box inside the
  platform's (``TOL`` allowed); otherwise it is over the edge and dirties its layer.
- Layer of a block = round((z - 0.015 - 0.01) / 0.03) with z its centre height
  (clamped at 0 for blocks leaning below the platform top).
- A block is tilted when its upright axis is more than ``TILT_MAX`` (0.2 rad) from
  vertical (any face up for a cube, a long side down for a brick, the base down for
  roofs, either end down for a cylinder); it is rotated when its yaw (modulo its
  symmetry: 90 deg for cubes, 180 deg for bricks and roofs, none for cylinders) is
  ``YAW_MAX`` (0.4 rad) or more. Either dirties its layer.
- Across the platform (x) a block only has to stay inside it, as in the reference;
  the side and centre rules below are along the platform (y).
- One cube (or cylinder) is left (smaller y, ``c__``) or right (``__c``) by the sign
  of its y offset from the centre y = -0.075, which must be at least 1.5 cm. A
  brick or roof must be within 1.5 cm of the centre in y. Two cubes are 3.3..6.75 cm
  apart, one on each side of the centre. Above a two-cube layer, each cube within
  7.5 mm (xy) of a cube below.
- Three or more blocks in a layer, mixed kinds, two blocks of a kind that does not
  pair, a kind without a layer in the graph's alphabet, an empty layer below a full
  one, or a stack the graph does not contain: the layer is dirty.

The result's structure is the longest clean prefix of layers, bottom up (the whole
stack when nothing is dirty); the flag is set when any layer is dirty. Progress
counts the blocks of that prefix, so a cluttered platform still credits the clean
layers below the clutter.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.goal_graph import PAIRED_BLOCKS, AbstractState, GoalGraph, StructureError
from services.actor import geometry as g

TOL = 0.001
CENTRE_TOL = 0.015
SIDE_MIN = 0.015
PAIR_DISTANCE = (0.033, 0.0675)
STACK_TOL = 0.0075
TILT_MAX = 0.2
YAW_MAX = 0.4


@dataclass(frozen=True)
class Reading:
    """The abstraction of a scene: its abstract state, clean layer names and why it is flagged."""

    state: AbstractState
    layers: tuple[str, ...]
    reason: str = ""


@dataclass(frozen=True)
class _Placed:
    kind: str
    xy: np.ndarray
    problem: str


def footprint(pose: g.BlockPose) -> tuple[float, float, float, float]:
    """xy bounding box (xmin, xmax, ymin, ymax) of a block."""
    lo, hi = pose.bounds
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def touches_platform(pose: g.BlockPose) -> bool:
    """True when the block's xy bounding box overlaps the platform's by more than TOL."""
    x0, x1, y0, y1 = footprint(pose)
    ox = min(x1, g.PLATFORM_X[1]) - max(x0, g.PLATFORM_X[0])
    oy = min(y1, g.PLATFORM_Y[1]) - max(y0, g.PLATFORM_Y[0])
    return ox > TOL and oy > TOL


def _inside_platform(pose: g.BlockPose) -> bool:
    x0, x1, y0, y1 = footprint(pose)
    return (
        x0 >= g.PLATFORM_X[0] - TOL
        and x1 <= g.PLATFORM_X[1] + TOL
        and y0 >= g.PLATFORM_Y[0] - TOL
        and y1 <= g.PLATFORM_Y[1] + TOL
    )


def _wrap(angle: float, period: float) -> float:
    return (angle + period / 2) % period - period / 2


def tilt_and_yaw(kind: str, rotation: np.ndarray) -> tuple[bool, float]:
    """(tilted, |yaw error|) of a block under the rules of this module."""
    up = rotation[2]  # z component of each body axis
    cos_max, sin_max = np.cos(TILT_MAX), np.sin(TILT_MAX)
    if kind == "cube":
        tilted = np.abs(up).max() < cos_max
        axis = int(np.argmin(np.abs(up)))
        yaw = _wrap(np.arctan2(rotation[1, axis], rotation[0, axis]), np.pi / 2)
    elif kind == "cylinder":
        tilted, yaw = abs(up[2]) < cos_max, 0.0
    else:
        if kind == "brick":
            tilted = abs(up[1]) > sin_max or max(abs(up[0]), abs(up[2])) < cos_max
        else:
            tilted = up[2] < cos_max
        yaw = _wrap(np.arctan2(rotation[1, 1], rotation[0, 1]) - np.pi / 2, np.pi)
    return bool(tilted), abs(float(yaw))


def _placed(pose: g.BlockPose) -> _Placed:
    xy = np.asarray(pose.position[:2], dtype=float)
    tilted, yaw = tilt_and_yaw(pose.kind, pose.rotation)
    if not _inside_platform(pose):
        problem = f"{pose.kind} over the platform edge"
    elif tilted:
        problem = f"{pose.kind} tilted"
    elif yaw >= YAW_MAX:
        problem = f"{pose.kind} rotated {yaw:.2f} rad"
    else:
        problem = ""
    return _Placed(pose.kind, xy, problem)


class _Alphabet:
    """The layer names of a graph by (kind, side): side is 'left', 'right', 'both' or 'centre'."""

    def __init__(self, graph: GoalGraph) -> None:
        self.names: dict[tuple[str, str], str] = {}
        for name, layer in graph.layers.items():
            left, right = name[0] != "_", name[-1] != "_"
            side = "both" if left and right else "left" if left else "right" if right else "centre"
            self.names[(layer.block, side)] = name
        self.pair_layers = {n for (_, side), n in self.names.items() if side == "both"}


def _classify(
    blocks: list[_Placed], below: list[_Placed], below_name: str | None, alphabet: _Alphabet
) -> tuple[str | None, str]:
    """(layer name, '') or (None, why the layer is dirty)."""
    kinds = {b.kind for b in blocks}
    if len(kinds) > 1:
        return None, f"mixed kinds {sorted(kinds)} in one layer"
    kind = blocks[0].kind
    if len(blocks) > 2:
        return None, f"{len(blocks)} blocks in one layer"
    centre_y = g.PLATFORM_CENTER[1]
    if kind in PAIRED_BLOCKS:
        if below_name in alphabet.pair_layers:
            for b in blocks:
                gap = min(float(np.linalg.norm(b.xy - s.xy)) for s in below)
                if gap > STACK_TOL:
                    return None, f"{kind} {gap:.4f} m from the block below"
        if len(blocks) == 1:
            dy = float(blocks[0].xy[1] - centre_y)
            if abs(dy) < SIDE_MIN:
                return None, f"single {kind} {abs(dy):.3f} m from the centre (needs {SIDE_MIN})"
            side = "left" if dy < 0 else "right"
        else:
            a, b = sorted(blocks, key=lambda p: float(p.xy[1]))
            dist = float(np.linalg.norm(a.xy - b.xy))
            if not PAIR_DISTANCE[0] <= dist <= PAIR_DISTANCE[1]:
                return None, f"two {kind}s {dist:.4f} m apart (needs {PAIR_DISTANCE})"
            if not a.xy[1] < centre_y < b.xy[1]:
                return None, f"two {kind}s on one side of the centre"
            side = "both"
    else:
        if len(blocks) > 1:
            return None, f"{len(blocks)} {kind}s in one layer"
        dy = abs(float(blocks[0].xy[1] - centre_y))
        if dy >= CENTRE_TOL:
            return None, f"{kind} {dy:.3f} m off the centre (needs < {CENTRE_TOL})"
        side = "centre"
    name = alphabet.names.get((kind, side))
    if name is None:
        return None, f"no layer for {kind} ({side}) in this graph"
    return name, ""


def read_structure(graph: GoalGraph, poses: Sequence[g.BlockPose]) -> Reading:
    """The abstraction of ``poses`` (the held block excluded) with the reason for a flag."""
    layers: dict[int, list[_Placed]] = {}
    for pose in poses:
        if touches_platform(pose):
            layer = max(0, g.layer_of(float(pose.position[2])))
            layers.setdefault(layer, []).append(_placed(pose))
    alphabet = _Alphabet(graph)
    names: list[str] = []
    reason = ""
    for k in range(max(layers, default=-1) + 1):
        blocks = layers.get(k, [])
        if not blocks:
            reason = f"layer {k + 1} is empty under layer {k + 2}"
            break
        problems = [b.problem for b in blocks if b.problem]
        if problems:
            reason = f"layer {k + 1}: {problems[0]}"
            break
        below = layers.get(k - 1, [])
        name, why = _classify(blocks, below, names[-1] if names else None, alphabet)
        if name is None:
            reason = f"layer {k + 1}: {why}"
            break
        try:
            graph.index(tuple(names + [name]))
        except StructureError as exc:
            reason = f"layer {k + 1}: {exc}"
            break
        names.append(name)
    state = AbstractState(graph.index(tuple(names)), bool(reason))
    return Reading(state, tuple(names), reason)


def abstract_state(graph: GoalGraph, poses: Sequence[g.BlockPose]) -> AbstractState:
    """(structure index, flag) of ``poses`` under the rules of this module."""
    return read_structure(graph, poses).state
