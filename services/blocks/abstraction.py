"""The abstraction function: true block poses -> (structure index, clutter flag).

The rules are the reference implementation's (docs/reference.md, "Abstraction rules of
the reference"). b = 0.03 m is the block size; every distance is 2-D, in xy; a
block's xy box is the bounding box of its vertices.

- Platform: a block whose xy box lies inside the platform's is on the platform.
  A block whose box overlaps the platform shrunk by 0.25b (7.5 mm) on every side
  but is not inside it is over the edge: it sets the flag and is left out of the
  layers. Every other block is supply and is ignored (``touches_platform`` is the
  overlap test).
- Layer of a block on the platform = round((z - 0.5b - 0.01) / b), z its centre
  height (Python's round; a negative layer, which only a block sunk into the
  platform could give, counts as layer 0).
- Layers are read bottom up. Reading stops at the first layer that is empty, that
  breaks a rule below (the layer is flagged and not read), or after a layer that is
  not buildable (a single cube, a roof, any small-roof layer; ``c_c``, ``_b_`` and
  ``y_y`` are buildable, as the graph's alphabet says) or that reaches the height
  limit. Any block above the last layer read sets the flag.
- Height limit: the graph's ``max_height`` (its tallest structure; 5 for the paper's
  graph, whatever the run's ``run.max_height``: a structure taller than the run's goals
  is read as it stands, which no goal of the run equals).
- The footprint (x, y, yaw) starts as the platform centre with yaw 0. Only layer 0
  replaces it: a brick or roof by its own centre and yaw (the yaw of its long axis,
  taken modulo a half turn since the block is symmetric under one; upright blocks
  give their Euler yaw), a valid pair by the mean of the two centres with yaw
  -atan(dx/dy) of their offset (dx, dy).
- The novel small roof and cylinder are read exactly as cubes are (the reference's
  rules for cubes apply to every paired kind): ``t__``/``__t``/``t_t`` and
  ``y__``/``__y``/``y_y`` in place of ``c__``/``__c``/``c_c``. What a layer stands on
  matters only through how many blocks it holds: a ``y_y`` pair supports the next
  layer as a ``c_c`` pair does, and a pair at layer 0 sets the footprint whatever its
  kind.
- One cube (or other paired kind): left (``c__``) when its offset from the footprint
  centre along the footprint's y axis (-sin yaw, cos yaw) is negative, else right
  (``__c``). At layer 0 any position counts; above a brick its centre must be at
  least 0.5b from the brick's centre; above a pair, within 0.25b of one of the two.
- Two cubes (or two of another paired kind): 1.1b < distance < 2.25b and
  |atan(dx/dy)| < 0.4 rad for their offset (dx, dy); above a pair, each within 0.25b
  of a block of that pair.
- A brick or roof: within 0.5b of the footprint centre (always true at layer 0, where
  it sets the footprint).
- Anything else flags its layer: three or more blocks, two kinds, two blocks of a
  kind that does not pair, a kind without a layer in the graph's alphabet.
- There is no tilt, toppling or per-block yaw test: a tilted block is read by its
  centre and xy box like any other.

The structure is the layers read; the flag is set by a flagged layer, a block over
the edge or a block above the last layer read. ``Reading.reason`` says why in words.

``Reading.margin_m`` is how close the reading sits to a rule's boundary: the smallest
distance, over every test that decided it (inside or over the platform's edge, a block's
layer, a pair's distance and angle, a block's distance from the blocks below or the
footprint, a single block's side), between the tested length and its threshold. An angle
test counts as the sideways shift that would cross it (pair distance x angle difference).
A flagged layer counts only the test that failed (the tests that passed in it would flag
it too), and a block's layer counts up to the layer above the one where reading stopped.
A reading within a millimetre or two of a boundary can flip with a nudge that a 2.5 mm
side-view pixel barely shows. ``Reading.margin_rule`` names the test that margin comes
from, one of ``RULES``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.goal_graph import PAIRED_BLOCKS, AbstractState, GoalGraph
from services.blocks import geometry as g

B = g.LAYER_HEIGHT  # block size b
EDGE_MARGIN = 0.25 * B  # the platform shrunk by this much decides what counts
STACK_TOL = 0.25 * B  # a cube above a pair: within this of a cube below
CENTRE_TOL = 0.5 * B  # brick/roof to the footprint; single cube away from a brick's centre
PAIR_DISTANCE = (1.1 * B, 2.25 * B)  # exclusive bounds
PAIR_ANGLE_MAX = 0.4  # rad, exclusive
RULES = (
    "platform edge x",  # the xy box against the platform's (or the 7.5 mm shrunk one's)
    # front or back edge: along the side view's depth axis
    "platform edge y",  # ... against its left or right edge: across the side view
    "layer",  # a block's height between two layers
    "over a pair",  # a block above a pair within 7.5 mm of a block below
    "off a centre",  # a single block above a single block at least 15 mm off its centre
    "side",  # a single block's side (left or right) of the footprint
    "pair spacing",  # two blocks 33..67.5 mm apart
    "pair angle",  # a pair's offset within 0.4 rad of y
    "footprint",  # a brick or roof within 15 mm of the footprint
)
"""The tests a margin can come from (``Reading.margin_rule``); data sets store an index
into this tuple, so names are only ever appended."""


def rule_index(rule: str) -> int:
    """``rule``'s index in ``RULES`` as data sets store it; -1 for "" (no test ran)."""
    return RULES.index(rule) if rule else -1


@dataclass(frozen=True)
class Reading:
    """The abstraction of a scene: its abstract state, the layers read and why it is flagged."""

    state: AbstractState
    layers: tuple[str, ...]
    reason: str = ""
    margin_m: float = math.inf  # see the module docstring; inf when no test ran
    margin_rule: str = ""  # the test of margin_m, one of RULES; "" when no test ran


@dataclass(frozen=True)
class _Frame:
    """The reference's footprint: a centre (x, y) and a yaw."""

    xy: np.ndarray
    yaw: float

    @property
    def y_axis(self) -> np.ndarray:
        return np.array([-math.sin(self.yaw), math.cos(self.yaw)])


def footprint(pose: g.BlockPose) -> tuple[float, float, float, float]:
    """xy bounding box (xmin, xmax, ymin, ymax) of a block."""
    lo, hi = pose.bounds
    return float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1])


def _platform_slacks(pose: g.BlockPose) -> tuple[list[float], list[float]]:
    """How far (m) each side of the block's xy box is inside (positive) or outside two
    conditions: overlapping the platform shrunk by ``EDGE_MARGIN`` (all positive: it
    counts) and lying inside the platform (all >= 0: it is on the platform)."""
    x0, x1, y0, y1 = footprint(pose)
    (px0, px1), (py0, py1), m = g.PLATFORM_X, g.PLATFORM_Y, EDGE_MARGIN
    touch = [px1 - m - x0, x1 - px0 - m, py1 - m - y0, y1 - py0 - m]
    inside = [x0 - px0, px1 - x1, y0 - py0, py1 - y1]
    return touch, inside


def _all_margin(slacks: list[float]) -> tuple[float, str]:
    """Distance to the boundary of 'every slack positive' (the smallest slack when all hold,
    else the largest violation) for ``_platform_slacks``' x, x, y, y slacks, and the rule
    of the edge that decides it."""
    low = min(slacks)  # the least slack decides both ways
    return abs(low), "platform edge x" if slacks.index(low) < 2 else "platform edge y"


def touches_platform(pose: g.BlockPose) -> bool:
    """True when the block counts for the abstraction: its xy box overlaps the platform
    shrunk by ``EDGE_MARGIN`` on every side."""
    return min(_platform_slacks(pose)[0]) > 0


def on_platform(pose: g.BlockPose) -> bool:
    """True when the block's xy box lies inside the platform's."""
    return min(_platform_slacks(pose)[1]) >= 0


def pair_angle(offset: np.ndarray) -> float:
    """atan(dx/dy) of a pair's offset (dx, dy): 0 for a pair along y (pi/2 when dy = 0)."""
    dx, dy = float(offset[0]), float(offset[1])
    return math.atan(dx / dy) if dy != 0.0 else math.pi / 2


def block_yaw(pose: g.BlockPose) -> float:
    """Yaw of a block's long (body y) axis, in [-pi/2, pi/2): its Euler yaw when upright,
    taken modulo a half turn."""
    axis = pose.rotation[:, 1]
    yaw = math.atan2(-float(axis[0]), float(axis[1]))
    return (yaw + math.pi / 2) % math.pi - math.pi / 2


class _Alphabet:
    """The layer names of a graph by (kind, side): side is 'left', 'right', 'both' or 'centre'."""

    def __init__(self, graph: GoalGraph) -> None:
        self.names: dict[tuple[str, str], str] = {}
        for name, layer in graph.layers.items():
            left, right = name[0] != "_", name[-1] != "_"
            side = "both" if left and right else "left" if left else "right" if right else "centre"
            self.names[(layer.block, side)] = name


def _dist(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.linalg.norm(a - b))


def _classify(
    k: int,
    blocks: list[g.BlockPose],
    below: list[g.BlockPose],
    frame: _Frame,
    alphabet: _Alphabet,
    near: list[tuple[float, str]],
) -> tuple[str | None, str, _Frame]:
    """(layer name, '', footprint) or (None, why the layer is flagged, footprint). Appends
    to ``near`` (the distance of each tested length from its threshold, the test's name)
    when the layer is read, and only the failed test's when it is flagged (the flagged
    state is the same whichever test fails, so the tests that passed do not decide it)."""
    passed: list[tuple[float, str]] = []

    def holds(ok: bool, distance: float, rule: str) -> bool:
        (passed if ok else near).append((distance, rule))
        return ok

    kinds = sorted({b.kind for b in blocks})
    if len(blocks) > 2:
        return None, f"{len(blocks)} blocks in one layer", frame
    if len(kinds) > 1:
        return None, f"two kinds ({', '.join(kinds)}) in one layer", frame
    kind = kinds[0]
    xy = [np.asarray(b.position[:2], dtype=float) for b in blocks]
    below_xy = [np.asarray(b.position[:2], dtype=float) for b in below]
    if kind in PAIRED_BLOCKS:
        if len(blocks) == 1:
            if len(below_xy) == 2:
                gap = min(_dist(xy[0], s) for s in below_xy)
                if not holds(gap <= STACK_TOL, abs(gap - STACK_TOL), "over a pair"):
                    return None, f"{kind} {gap * 1000:.1f} mm from the pair below (max 7.5)", frame
            elif len(below_xy) == 1:
                off = _dist(xy[0], below_xy[0])
                if not holds(off >= CENTRE_TOL, abs(off - CENTRE_TOL), "off a centre"):
                    why = f"{kind} {off * 1000:.1f} mm from the centre of the block below (min 15)"
                    return None, why, frame
            along = float(np.dot(xy[0] - frame.xy, frame.y_axis))
            passed.append((abs(along), "side"))
            side = "left" if along < 0 else "right"
        else:
            offset = xy[1] - xy[0]
            dist = float(np.linalg.norm(offset))
            apart = min(abs(dist - PAIR_DISTANCE[0]), abs(dist - PAIR_DISTANCE[1]))
            if not holds(PAIR_DISTANCE[0] < dist < PAIR_DISTANCE[1], apart, "pair spacing"):
                return None, f"two {kind}s {dist * 1000:.1f} mm apart (needs 33..67.5)", frame
            angle = pair_angle(offset)
            turn = dist * abs(abs(angle) - PAIR_ANGLE_MAX)
            if not holds(abs(angle) < PAIR_ANGLE_MAX, turn, "pair angle"):
                return None, f"two {kind}s at {abs(angle):.2f} rad to y (max 0.4)", frame
            if len(below_xy) == 2:
                for p in xy:
                    gap = min(_dist(p, s) for s in below_xy)
                    if not holds(gap <= STACK_TOL, abs(gap - STACK_TOL), "over a pair"):
                        why = f"{kind} {gap * 1000:.1f} mm from the pair below (max 7.5)"
                        return None, why, frame
            if k == 0:
                frame = _Frame((xy[0] + xy[1]) / 2, -angle)
            side = "both"
    else:
        if len(blocks) > 1:
            return None, f"two {kind}s in one layer", frame
        if k == 0:
            frame = _Frame(xy[0], block_yaw(blocks[0]))
        else:
            off = _dist(xy[0], frame.xy)
            if not holds(off <= CENTRE_TOL, abs(off - CENTRE_TOL), "footprint"):
                return None, f"{kind} {off * 1000:.1f} mm from the footprint (max 15)", frame
        side = "centre"
    name = alphabet.names.get((kind, side))
    if name is None:
        return None, f"no layer for {kind} ({side}) in this graph", frame
    near.extend(passed)
    return name, "", frame


def read_structure(graph: GoalGraph, poses: Sequence[g.BlockPose]) -> Reading:
    """The abstraction of ``poses`` (the held block excluded) with the reason for a flag."""
    limit = graph.max_height
    layers: dict[int, list[g.BlockPose]] = {}
    edge: list[g.BlockPose] = []
    near: list[tuple[float, str]] = []
    levels: list[tuple[int, float]] = []  # (layer, distance from its layer's boundary)
    for pose in poses:
        touch, inside = _platform_slacks(pose)
        near.append(_all_margin(touch))
        if min(touch) <= 0:
            continue
        near.append(_all_margin(inside))
        if min(inside) < 0:
            edge.append(pose)
            continue
        z = float(pose.position[2])
        level = (z - B / 2 - g.PLATFORM_TOP) / B  # layer boundaries at half-integers; any
        # level below 0.5 is layer 0
        layer = max(0, g.layer_of(z))
        levels.append((layer, B * (0.5 - level if level < 0.5 else abs(0.5 - abs(level - layer)))))
        layers.setdefault(layer, []).append(pose)
    alphabet = _Alphabet(graph)
    frame = _Frame(np.array(g.PLATFORM_CENTER, dtype=float), 0.0)
    names: list[str] = []
    reasons: list[str] = []
    stop = f"the height limit is {limit}"
    for k in range(limit):
        blocks = layers.get(k, [])
        if not blocks:
            stop = f"layer {k + 1} is empty"
            break
        name, why, frame = _classify(k, blocks, layers.get(k - 1, []), frame, alphabet, near)
        if name is None:
            reasons.append(f"layer {k + 1}: {why}")
            break
        names.append(name)
        if not graph.layers[name].buildable:
            stop = f"{name} in layer {k + 1} is not buildable"
            break
    if not reasons:
        above = sorted((k, p.kind) for k, ps in layers.items() if k >= len(names) for p in ps)
        if above:
            k, kind = above[0]
            more = f" and {len(above) - 1} more" if len(above) > 1 else ""
            reasons.append(f"{kind} in layer {k + 1}{more} above the layers read ({stop})")
    if edge:
        more = f" and {len(edge) - 1} more" if len(edge) > 1 else ""
        reasons.append(f"{edge[0].kind}{more} over the platform edge")
    # a block's layer decides the reading up to the layer above the one that stopped it
    near.extend((m, "layer") for k, m in levels if k <= len(names) + 1)
    state = AbstractState(graph.index(tuple(names)), bool(reasons))
    margin, rule = min(near, default=(math.inf, ""))  # on a tie, the first rule by name
    return Reading(state, tuple(names), "; ".join(reasons), margin, rule)


def abstract_state(graph: GoalGraph, poses: Sequence[g.BlockPose]) -> AbstractState:
    """(structure index, flag) of ``poses`` under the rules of this module."""
    return read_structure(graph, poses).state
