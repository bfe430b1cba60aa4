"""The abstraction function on hand-made poses (no physics), each rule on both sides of its
threshold (b = 0.03 m)."""

from __future__ import annotations

import numpy as np
import pytest

from common.goal_graph import AbstractState, GoalGraph, default_graph
from services.blocks import geometry as g
from services.blocks.abstraction import (
    RULES,
    abstract_state,
    block_yaw,
    on_platform,
    read_structure,
    touches_platform,
)

G = default_graph()
NOVEL = G.extended()
XC, YC = g.PLATFORM_CENTER
TOP = g.PLATFORM_TOP
D = g.CUBE_SIDE_OFFSET
FLAGGED_EMPTY = AbstractState(0, True)


def on(kind: str, dy: float = 0.0, layer: int = 0, dx: float = 0.0, **angles: float) -> g.BlockPose:
    """A block resting in ``layer`` at an offset from the platform centre."""
    z = TOP + layer * g.LAYER_HEIGHT + g.shape(kind).half_height
    return g.block_pose(kind, XC + dx, YC + dy, z, **angles)


def pair(angle: float = 0.0, dist: float = 2 * D, dx: float = 0.0, layer: int = 0) -> list:
    """Two cubes ``dist`` apart about (XC + dx, YC) with atan(dx/dy) of their offset = ``angle``."""
    hx, hy = dist / 2 * np.sin(angle), dist / 2 * np.cos(angle)
    return [on("cube", -hy, layer, dx - hx), on("cube", hy, layer, dx + hx)]


def state(name: str, flag: bool = False, graph=G) -> AbstractState:
    return AbstractState(graph.index(name), flag)


def test_empty_platform_and_supply_blocks_are_ignored() -> None:
    supply = [g.block_pose("cube", 0.4, 0.1), g.block_pose("brick", 0.45, -0.1)]
    assert abstract_state(G, []) == AbstractState(0, False)
    assert abstract_state(G, supply) == AbstractState(0, False)


@pytest.mark.parametrize(
    ("blocks", "name"),
    [
        ([on("brick")], "_b_"),
        ([on("roof")], "_r_"),
        ([on("cube", -D)], "c__"),
        ([on("cube", +D)], "__c"),
        ([on("cube", -D), on("cube", +D)], "c_c"),
        ([on("brick"), on("roof", layer=1)], "_b_,_r_"),
        ([on("cube", -D), on("cube", D), on("brick", layer=1)], "c_c,_b_"),
        ([on("brick"), on("cube", -D, layer=1)], "_b_,c__"),
        (
            [on("cube", -D), on("cube", D), on("cube", -D, 1), on("cube", D, 1), on("roof", 0, 2)],
            "c_c,c_c,_r_",
        ),
    ],
)
def test_clean_structures(blocks: list[g.BlockPose], name: str) -> None:
    reading = read_structure(G, blocks + [g.block_pose("cube", 0.4, 0.1)])
    assert reading.state == state(name), reading.reason
    assert reading.reason == ""


# -- the platform and the 0.25b clutter margin ----------------------------------------------------
@pytest.mark.parametrize(
    ("x", "y", "expected"),
    [
        (0.6195, YC - D, "c__"),  # box inside the platform (x max 0.6345 <= 0.635)
        (0.6205, YC - D, "flag"),  # 0.5 mm over the edge, overlaps the shrunk platform
        (0.6420, YC - D, "flag"),  # overlaps the shrunk platform (x < 0.6275) by 0.5 mm
        (0.6430, YC - D, "ignored"),  # 0.5 mm short of the shrunk platform: supply
        (XC, g.PLATFORM_Y[1] - 0.0155, "__c"),  # inside along y
        (XC, -0.008, "flag"),  # y min -0.023 < -0.0225
        (XC, -0.007, "ignored"),  # y min -0.022 > -0.0225
        (XC, g.PLATFORM_Y[0] - 0.007, "flag"),  # the low-y side: y max -0.127 > -0.1275
        (XC, g.PLATFORM_Y[0] - 0.008, "ignored"),  # y max -0.128
    ],
)
def test_platform_and_the_clutter_margin(x: float, y: float, expected: str) -> None:
    cube = g.block_pose("cube", x, y, TOP + 0.015)
    reading = read_structure(G, [cube])
    if expected == "flag":
        assert reading.state == FLAGGED_EMPTY and "edge" in reading.reason
        assert touches_platform(cube) and not on_platform(cube)
    elif expected == "ignored":
        assert reading.state == AbstractState(0, False) and not touches_platform(cube)
    else:
        assert reading.state == state(expected) and on_platform(cube)


def test_a_block_over_the_edge_flags_but_does_not_stop_the_reading() -> None:
    stray = g.block_pose("cube", 0.63, YC, 0.015)  # on the ground against the platform
    reading = read_structure(G, [*pair(), on("brick", layer=1), stray])
    assert reading.state == state("c_c,_b_", True)
    assert reading.layers == ("c_c", "_b_") and "edge" in reading.reason


def test_touching_the_platform() -> None:
    assert touches_platform(on("cube"))
    beside = g.block_pose("cube", g.PLATFORM_X[1] + 0.015, YC)  # flush with the platform side
    assert not touches_platform(beside)


# -- layers ---------------------------------------------------------------------------------------
def test_layer_rounding_boundary() -> None:
    # layer = round((z - 0.015 - 0.01) / 0.03): the 0/1 boundary is z = 0.04, 1/2 is z = 0.07
    assert abstract_state(G, [g.block_pose("brick", XC, YC, 0.0399)]) == state("_b_")
    high = read_structure(G, [g.block_pose("brick", XC, YC, 0.0401)])
    assert high.state == FLAGGED_EMPTY and "layer 1 is empty" in high.reason
    brick = g.block_pose("brick", XC, YC, 0.0699)
    assert abstract_state(G, [*pair(), brick]) == state("c_c,_b_")
    brick = g.block_pose("brick", XC, YC, 0.0701)
    assert abstract_state(G, [*pair(), brick]) == state("c_c", True)


def test_height_limit() -> None:
    five = [on("brick", layer=k) for k in range(5)]
    assert abstract_state(G, five) == state("_b_,_b_,_b_,_b_,_b_")
    six = read_structure(G, [*five, on("roof", layer=5)])
    assert six.state == state("_b_,_b_,_b_,_b_,_b_", True)
    assert "height limit is 5" in six.reason
    # a graph of height 1 stops after one layer
    low = GoalGraph(1)
    assert abstract_state(low, five[:1]) == AbstractState(low.index("_b_"), False)
    assert abstract_state(low, five[:2]) == AbstractState(low.index("_b_"), True)


def test_reading_stops_after_a_layer_that_is_not_buildable() -> None:
    # nothing may start on a single cube
    reading = read_structure(G, [on("cube", -D), on("cube", -D, 1)])
    assert reading.state == state("c__", True)
    assert reading.layers == ("c__",) and "not buildable" in reading.reason
    # a roof ends a stack
    assert abstract_state(G, [on("roof"), on("brick", layer=1)]) == state("_r_", True)


def test_three_blocks_mixed_kinds_and_layer_gaps() -> None:
    three = [on("cube", -0.04), on("cube", 0.0), on("cube", 0.04)]
    assert read_structure(G, three).state == FLAGGED_EMPTY
    mixed = read_structure(G, [on("cube", -D), on("brick", 0.01)])
    assert mixed.state == FLAGGED_EMPTY and "two kinds" in mixed.reason
    bricks = read_structure(G, [on("brick", dx=-0.016), on("brick", dx=0.016)])
    assert bricks.state == FLAGGED_EMPTY and "two bricks" in bricks.reason
    gap = read_structure(G, [on("brick"), on("roof", layer=2)])
    assert gap.state == state("_b_", True)
    assert "empty" in gap.reason


# -- the footprint and single cubes ---------------------------------------------------------------
def test_a_single_cube_at_layer_0_counts_anywhere_by_its_side() -> None:
    assert abstract_state(G, [on("cube", -0.001)]) == state("c__")
    assert abstract_state(G, [on("cube", 0.001)]) == state("__c")
    assert abstract_state(G, [on("cube", 0.001, dx=0.02)]) == state("__c")


def test_the_side_follows_the_footprint_yaw() -> None:
    # a brick turned by 0.3 rad: its y axis is (-sin 0.3, cos 0.3), so +x is its left
    for yaw in (0.3, 0.3 + np.pi, 0.3 - np.pi):  # a half turn is the same brick
        brick = on("brick", yaw=yaw)
        assert abstract_state(G, [brick, on("cube", 0.0, 1, dx=0.02)]) == state("_b_,c__")
        assert abstract_state(G, [brick, on("cube", 0.0, 1, dx=-0.02)]) == state("_b_,__c")
    assert block_yaw(on("brick", yaw=np.pi + 0.2)) == pytest.approx(0.2)
    assert block_yaw(on("roof", yaw=-0.3)) == pytest.approx(-0.3)


def test_single_cube_above_a_brick_at_least_half_b_from_its_centre() -> None:
    brick = on("brick")
    assert abstract_state(G, [brick, on("cube", -0.0155, 1)]) == state("_b_,c__")
    close = read_structure(G, [brick, on("cube", -0.0145, 1)])
    assert close.state == state("_b_", True) and "centre of the block below" in close.reason
    # 2-D distance: 15.6 mm although both components are 11 mm
    assert abstract_state(G, [brick, on("cube", 0.011, 1, dx=0.011)]) == state("_b_,__c")
    assert abstract_state(G, [brick, on("cube", 0.010, 1, dx=0.010)]) == state("_b_", True)


def test_single_cube_above_a_pair_within_quarter_b_of_one() -> None:
    base = pair()
    assert abstract_state(G, [*base, on("cube", -D + 0.0074, 1)]) == state("c_c,c__")
    shifted = read_structure(G, [*base, on("cube", -D + 0.0076, 1)])
    assert shifted.state == state("c_c", True)
    assert "from the pair below" in shifted.reason
    assert abstract_state(G, [*base, on("cube", D, 1, dx=-0.0074)]) == state("c_c,__c")
    assert abstract_state(G, [*base, on("cube", D, 1, dx=-0.0076)]) == state("c_c", True)


# -- pairs ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("dist", "ok"), [(0.0329, False), (0.0331, True), (0.0674, True), (0.0676, False)]
)
def test_pair_distance_window(dist: float, ok: bool) -> None:
    reading = read_structure(G, pair(dist=dist))
    assert reading.state == (state("c_c") if ok else FLAGGED_EMPTY)
    assert ok or "apart" in reading.reason


@pytest.mark.parametrize(
    ("angle", "ok"),
    [(0.39, True), (0.41, False), (-0.39, True), (-0.41, False), (np.pi / 2, False)],
)
def test_pair_angle(angle: float, ok: bool) -> None:
    reading = read_structure(G, pair(angle))
    assert reading.state == (state("c_c") if ok else FLAGGED_EMPTY), reading.reason
    assert ok or "rad" in reading.reason


def test_pair_above_a_pair_each_within_quarter_b() -> None:
    base = pair()
    ok = [on("cube", -D, 1), on("cube", D + 0.0074, 1)]
    assert abstract_state(G, [*base, *ok]) == state("c_c,c_c")
    off = read_structure(G, [*base, on("cube", -D, 1), on("cube", D + 0.0076, 1)])
    assert off.state == state("c_c", True) and "from the pair below" in off.reason


def test_a_pair_on_a_brick_only_needs_distance_and_angle() -> None:
    assert abstract_state(G, [on("brick"), *pair(dx=0.01, layer=1)]) == state("_b_,c_c")


def test_a_pair_at_layer_0_sets_the_footprint() -> None:
    base = pair(0.3, dx=0.016)  # mean (XC + 0.016, YC)
    assert abstract_state(G, [*base, on("roof", layer=1, dx=0.016)]) == state("c_c,_r_")
    assert abstract_state(G, [*base, on("roof", layer=1)]) == state("c_c", True)


# -- bricks and roofs -----------------------------------------------------------------------------
def test_brick_or_roof_within_half_b_of_the_footprint() -> None:
    # at layer 0 anywhere on the platform: the brick is the footprint
    assert abstract_state(G, [on("brick", dx=0.02)]) == state("_b_")
    assert abstract_state(G, [on("brick", 0.014)]) == state("_b_")
    base = [on("brick", dx=-0.01)]
    assert abstract_state(G, [*base, on("roof", 0.0, 1, dx=0.0045)]) == state("_b_,_r_")
    far = read_structure(G, [*base, on("roof", 0.0, 1, dx=0.0055)])
    assert far.state == state("_b_", True) and "footprint" in far.reason
    # 2-D distance: 15.6 mm off although both components are 11 mm
    assert abstract_state(G, [*base, on("roof", 0.010, 1, dx=0.0)]) == state("_b_,_r_")
    assert abstract_state(G, [*base, on("roof", 0.011, 1, dx=0.001)]) == state("_b_", True)
    assert abstract_state(G, [*pair(), on("brick", 0.0, 1, dx=0.014)]) == state("c_c,_b_")
    assert abstract_state(G, [*pair(), on("brick", 0.0, 1, dx=0.016)]) == state("c_c", True)


def test_brick_over_the_platform_edge_sets_the_flag() -> None:
    reading = read_structure(G, [on("brick", dx=0.03)])
    assert reading.state == FLAGGED_EMPTY
    assert "edge" in reading.reason


def test_there_is_no_tilt_or_yaw_test() -> None:
    assert abstract_state(G, [on("brick", pitch=0.3)]) == state("_b_")
    assert abstract_state(G, [on("brick", yaw=0.35)]) == state("_b_")
    assert abstract_state(G, [on("roof", roll=np.pi)]) == state("_r_")
    assert abstract_state(G, [on("cube", -D, yaw=0.5), on("cube", D, pitch=0.4)]) == state("c_c")


# -- novel objects, progress ----------------------------------------------------------------------
def test_novel_objects_read_in_the_extended_graph_only() -> None:
    blocks = [on("cylinder", -D), on("cylinder", D), on("small_roof", -D, layer=1)]
    assert abstract_state(NOVEL, blocks) == state("y_y,t__", graph=NOVEL)
    assert abstract_state(G, blocks) == FLAGGED_EMPTY
    close = [on("cylinder", -0.0164), on("cylinder", 0.0164)]
    assert abstract_state(NOVEL, close) == FLAGGED_EMPTY
    assert abstract_state(NOVEL, [on("cylinder", 0.001)]) == state("__y", graph=NOVEL)


def test_progress_counts_the_clean_prefix() -> None:
    goal = G.index("c_c,_b_,_r_")
    built = read_structure(G, [on("cube", -D), on("cube", D), on("brick", 0.03, 1)])
    assert built.state == state("c_c", True)
    assert G.correct_blocks(built.state.structure, goal) == 2


@pytest.mark.parametrize(
    ("blocks", "flag", "margin_mm", "rule"),
    [
        # a pair 45 mm apart: its distance test, 12 mm above the 33 mm bound, is the closest
        (pair(), False, 12.0, "pair spacing"),
        (pair(dist=0.040), False, 7.0, "pair spacing"),
        # a cube 7 or 8 mm from the left cube below: half a millimetre from the 7.5 mm bound
        ([*pair(), on("cube", -D + 0.007, layer=1)], False, 0.5, "over a pair"),
        ([*pair(), on("cube", -D + 0.008, layer=1)], True, 0.5, "over a pair"),
        # a brick whose box ends 1 mm past the platform's front edge: over the edge
        ([on("brick", dx=-(g.PLATFORM_HALF[0] - 0.015) - 0.001)], True, 1.0, "platform edge x"),
        # a cube whose box ends 1 mm past the platform's left edge: over the edge, across
        ([on("cube", -(g.PLATFORM_HALF[1] - 0.015) - 0.001)], True, 1.0, "platform edge y"),
        # a pair at 0.7 rad: only the failed angle test counts, not the distance test that
        # passed by 0.5 mm (a pair under 33 mm apart would be flagged the same)
        (pair(angle=0.7, dist=0.0335), True, 0.0335 * 0.3 * 1000, "pair angle"),
        # a brick raised to 0.45 of a layer: 1.5 mm below layer 1's boundary
        ([g.block_pose("brick", XC, YC, TOP + 0.015 + 0.45 * g.LAYER_HEIGHT)], False, 1.5, "layer"),
        # a single cube 2 mm left of the centre line: 2 mm from reading as right
        ([on("cube", -0.002)], False, 2.0, "side"),
        # a cube on a brick 16 mm off its centre: 1 mm from the 15 mm minimum
        ([on("brick"), on("cube", 0.016, layer=1)], False, 1.0, "off a centre"),
        # a roof on a brick 14 mm off the footprint: 1 mm inside the 15 mm maximum
        ([on("brick"), on("roof", 0.014, layer=1)], False, 1.0, "footprint"),
    ],
)
def test_the_reading_records_its_distance_from_the_nearest_rule_boundary(
    blocks: list, flag: bool, margin_mm: float, rule: str
) -> None:
    reading = read_structure(G, blocks)
    assert reading.state.flag is flag
    assert reading.margin_m * 1000 == pytest.approx(margin_mm, abs=1e-6)
    assert reading.margin_rule == rule and rule in RULES
    assert read_structure(G, []).margin_rule == ""  # no test ran
