"""The abstraction function on hand-made poses (no physics)."""

from __future__ import annotations

import numpy as np
import pytest

from common.goal_graph import AbstractState, default_graph
from services.actor import geometry as g
from services.actor.abstraction import (
    abstract_state,
    read_structure,
    tilt_and_yaw,
    touches_platform,
)

G = default_graph()
NOVEL = G.extended()
XC, YC = g.PLATFORM_CENTER
TOP = g.PLATFORM_TOP
D = g.CUBE_SIDE_OFFSET


def on(kind: str, dy: float = 0.0, layer: int = 0, dx: float = 0.0, **angles: float) -> g.BlockPose:
    """A block resting in ``layer`` at an offset from the platform centre."""
    z = TOP + layer * g.LAYER_HEIGHT + g.shape(kind).half_height
    return g.block_pose(kind, XC + dx, YC + dy, z, **angles)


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


def test_left_is_smaller_y_and_the_side_offset_threshold() -> None:
    assert abstract_state(G, [on("cube", -0.0155)]) == state("c__")
    assert abstract_state(G, [on("cube", 0.0155)]) == state("__c")
    centred = read_structure(G, [on("cube", 0.01)])
    assert centred.state == AbstractState(0, True)
    assert "from the centre" in centred.reason


def test_brick_must_be_centred_within_1_5_cm() -> None:
    assert abstract_state(G, [on("brick", 0.014)]) == state("_b_")
    assert abstract_state(G, [on("brick", 0.016)]) == AbstractState(0, True)
    # across the platform only the platform's edge counts (PAPER.md): x is free inside it
    assert abstract_state(G, [on("brick", 0.0, dx=0.016)]) == state("_b_")
    assert abstract_state(G, [on("brick", 0.0, dx=0.03)]) == AbstractState(0, True)


@pytest.mark.parametrize(
    ("gap", "ok"), [(0.032, False), (0.034, True), (0.067, True), (0.069, False)]
)
def test_two_cube_distance_window(gap: float, ok: bool) -> None:
    blocks = [on("cube", -gap / 2), on("cube", gap / 2)]
    assert abstract_state(G, blocks) == (state("c_c") if ok else AbstractState(0, True))


def test_two_cubes_need_small_yaw() -> None:
    assert abstract_state(G, [on("cube", -D, yaw=0.3), on("cube", D)]) == state("c_c")
    assert abstract_state(G, [on("cube", -D, yaw=0.5), on("cube", D)]) == AbstractState(0, True)
    # a cube turned by 90 degrees is the same cube
    assert abstract_state(G, [on("cube", -D, yaw=np.pi / 2), on("cube", D)]) == state("c_c")


def test_cubes_above_two_cubes_must_sit_on_a_cube() -> None:
    base = [on("cube", -D), on("cube", D)]
    assert abstract_state(G, base + [on("cube", -D + 0.007, 1)]) == state("c_c,c__")
    shifted = read_structure(G, base + [on("cube", -D + 0.009, 1)])
    assert shifted.state == state("c_c", True)
    assert "from the block below" in shifted.reason


def test_brick_over_the_platform_edge_sets_the_flag() -> None:
    reading = read_structure(G, [on("brick", dx=0.03)])
    assert reading.state == AbstractState(0, True)
    assert "edge" in reading.reason


def test_tilted_and_rotated_blocks_set_the_flag() -> None:
    assert abstract_state(G, [on("brick", pitch=0.3)]) == AbstractState(0, True)
    assert abstract_state(G, [on("brick", yaw=0.5)]) == AbstractState(0, True)
    assert abstract_state(G, [on("roof", roll=np.pi)]) == AbstractState(0, True)
    # a brick rolled onto another long side is still a flat brick
    assert abstract_state(G, [on("brick", pitch=np.pi / 2)]) == state("_b_")


def test_three_blocks_mixed_kinds_and_layer_gaps() -> None:
    three = [on("cube", -0.04), on("cube", 0.0), on("cube", 0.04)]
    assert abstract_state(G, three) == AbstractState(0, True)
    assert abstract_state(G, [on("cube", -D), on("brick", 0.01)]) == AbstractState(0, True)
    gap = read_structure(G, [on("brick"), on("roof", layer=2)])
    assert gap.state == state("_b_", True)
    assert "empty" in gap.reason


def test_structure_outside_the_graph_keeps_the_clean_prefix() -> None:
    # nothing may start on a single cube
    reading = read_structure(G, [on("cube", -D), on("cube", -D, 1)])
    assert reading.state == state("c__", True)
    assert reading.layers == ("c__",)
    # a roof ends a stack
    assert abstract_state(G, [on("roof"), on("brick", layer=1)]) == state("_r_", True)


def test_novel_objects_read_in_the_extended_graph_only() -> None:
    blocks = [on("cylinder", -D), on("cylinder", D), on("small_roof", layer=1)]
    assert abstract_state(NOVEL, blocks) == state("y_y,_t_", graph=NOVEL)
    assert abstract_state(G, blocks) == AbstractState(0, True)


def test_tilt_and_yaw_measure() -> None:
    assert tilt_and_yaw("cube", g.euler_matrix(yaw=0.1)) == (False, pytest.approx(0.1))
    assert tilt_and_yaw("roof", g.euler_matrix(yaw=np.pi + 0.2)) == (False, pytest.approx(0.2))
    assert tilt_and_yaw("cylinder", g.euler_matrix(pitch=0.3))[0] is True


def test_touching_the_platform() -> None:
    assert touches_platform(on("cube"))
    beside = g.block_pose("cube", g.PLATFORM_X[1] + 0.015, YC)  # flush with the platform side
    assert not touches_platform(beside)


def test_progress_counts_the_clean_prefix() -> None:
    goal = G.index("c_c,_b_,_r_")
    built = read_structure(G, [on("cube", -D), on("cube", D), on("brick", 0.03, 1)])
    assert built.state == state("c_c", True)
    assert G.correct_blocks(built.state.structure, goal) == 2
