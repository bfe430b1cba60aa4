"""Novel objects (issue 13): the small roof ``t`` and the cylinder ``y`` in the goal graph,
the goal sets, the abstraction (both sides of each threshold) and the oracle.

The graph counts are checked against an enumeration written here from the reference's
rules, independently of ``GoalGraph``: a structure of height k is k - 1 buildable
layers then any top layer.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from common.goal_graph import AbstractState, GoalGraph, default_graph, novel_graph, parse_objects
from common.goal_sets import TRANSFER_GOALS, parse_goal_set
from common.graph_stats import graph_stats
from services.blocks import geometry as g
from services.blocks.abstraction import abstract_state, read_structure
from services.blocks.env import BlockEnv
from services.blocks.oracle import Oracle, Target, build_plan

BASE = default_graph()
NOVEL = novel_graph("t,y")
XC, YC = g.PLATFORM_CENTER
D = g.CUBE_SIDE_OFFSET

# -- the graph, counted independently --------------------------------------------------------------
PAIRS = {"c": "cube", "t": "small_roof", "y": "cylinder"}


def reference_alphabet(objects: str) -> tuple[list[str], list[str], set[str]]:
    """(buildable layers, every layer, complete layers nothing stands on) for ``objects``."""
    paired = "c" + objects
    buildable = ["_b_"] + [f"{k}_{k}" for k in paired if k != "t"]
    layers = ["_b_", "_r_"] + [name for k in paired for name in (f"{k}__", f"__{k}", f"{k}_{k}")]
    terminal = {"_r_"} | ({"t_t"} if "t" in objects else set())
    return buildable, layers, terminal


def reference_structures(objects: str, max_height: int = 5) -> list[tuple[str, ...]]:
    buildable, layers, _ = reference_alphabet(objects)
    return [
        (*below, top)
        for h in range(1, max_height + 1)
        for below in itertools.product(buildable, repeat=h - 1)
        for top in layers
    ]


def is_pair(layer: str) -> bool:
    return layer[0] == layer[2] != "_"


def reference_counts(objects: str, h: int) -> dict[str, object]:
    _, _, terminal = reference_alphabet(objects)
    structures = reference_structures(objects, h)
    goals = [s for s in structures if not s[-1].startswith("__")]  # left before right
    complete = [s for s in goals if is_pair(s[-1]) or s[-1][1] != "_"]
    ends = [s for s in complete if s[-1] in terminal or len(s) == h]
    blocks = [sum(1 + is_pair(x) for x in s) for s in ends]
    return {
        "structures": len(structures) + 1,
        # one edge into a structure per way to take its top block off
        "edges": sum(1 + is_pair(s[-1]) for s in structures),
        "goals": len(goals),
        "novel_goals": sum(any(x[0] in "ty" or x[2] in "ty" for x in s) for s in goals),
        "end_goals": len(ends),
        "goals_by_height": [sum(len(s) == k for s in goals) for k in range(1, h + 1)],
        "mean_path_length_end_goals": round(sum(blocks) / len(blocks), 2),
    }


@pytest.mark.parametrize("objects", ["", "t", "y", "ty"])
@pytest.mark.parametrize("h", [1, 3, 5])
def test_counts_match_an_independent_enumeration(objects: str, h: int) -> None:
    stats = graph_stats(novel_graph(list(objects)), h)
    expected = reference_counts(objects, h)
    assert {k: stats[k] for k in expected} == expected
    assert set(novel_graph(list(objects)).structures) == {(), *reference_structures(objects)}


def test_exact_extended_counts() -> None:
    # height k holds 3^(k-1) * 11 structures with both objects (buildable c_c, _b_, y_y;
    # tops c__ __c c_c _b_ _r_ t__ __t t_t y__ __y y_y), 2^(k-1) * 8 with t, 3^(k-1) * 8 with y
    table = {
        "t,y": (1332, 1694, [8, 32, 104, 320, 968], [5, 17, 53, 161, 485]),
        "t": (249, 310, [6, 18, 42, 90, 186], [4, 10, 22, 46, 94]),
        "y": (969, 1210, [6, 24, 78, 240, 726], [4, 13, 40, 121, 364]),
        "": (156, 186, [4, 12, 28, 60, 124], [3, 7, 15, 31, 63]),
    }
    for objects, (structures, edges, goals, ends) in table.items():
        stats = graph_stats(novel_graph(objects))
        assert (stats["structures"], stats["edges"]) == (structures, edges), objects
        assert stats["goals_by_max_height"] == goals, objects
        assert stats["end_goals_by_max_height"] == ends, objects
    assert NOVEL.state_size == 1333
    assert graph_stats(NOVEL)["mean_path_length_end_goals"] == 7.85


def test_every_index_keeps_its_meaning() -> None:
    only_t, only_y = novel_graph("t"), novel_graph("y")
    for ext in (only_t, only_y, NOVEL):
        assert ext.structures[: len(BASE)] == BASE.structures
        assert all(ext.is_novel(i) for i in range(len(BASE), len(ext)))
        assert not any(ext.is_novel(i) for i in range(len(BASE)))
    assert NOVEL.structures[: len(only_t)] == only_t.structures
    # new structures follow in the documented order: height, then layers in alphabet order
    assert [NOVEL.name(i) for i in range(156, 162)] == [
        "t__",
        "__t",
        "t_t",
        "c_c,t__",
        "c_c,__t",
        "c_c,t_t",
    ]
    assert NOVEL.name(len(only_t)) == "y__"
    assert novel_graph("y,t") is NOVEL and novel_graph(["t", "y"]) is NOVEL


def test_small_roof_is_terminal_and_cylinder_pair_is_buildable() -> None:
    for name in ("t__,_b_", "t_t,c__", "__t,t_t"):
        with pytest.raises(ValueError, match="nothing can stand on"):
            NOVEL.index(name)
    assert NOVEL.children(NOVEL.index("t__")) == [NOVEL.index("t_t")]
    assert NOVEL.children(NOVEL.index("_b_,t_t")) == []
    on_y = {NOVEL.name(i) for i in NOVEL.children(NOVEL.index("y_y"))}
    on_c = {NOVEL.name(i).replace("c_c,", "y_y,", 1) for i in NOVEL.children(NOVEL.index("c_c"))}
    assert on_y == on_c and "y_y,_r_" in on_y and "y_y,t__" in on_y
    # end goals: two small roofs end a goal at any height, one never does
    assert NOVEL.is_end_goal(NOVEL.index("t_t"), 3)
    assert NOVEL.is_end_goal(NOVEL.index("c_c,t_t"), 5)
    assert not NOVEL.is_end_goal(NOVEL.index("c_c,t__"), 2)
    assert not NOVEL.is_end_goal(NOVEL.index("c_c,y_y"), 3)
    assert NOVEL.is_end_goal(NOVEL.index("c_c,y_y"), 2)
    assert not NOVEL.is_goal(NOVEL.index("_b_,__t")) and not NOVEL.is_goal(NOVEL.index("__y"))


def test_object_letters() -> None:
    assert parse_objects("y, t") == ("t", "y") and parse_objects("") == ()
    with pytest.raises(ValueError, match="unknown novel object 'x'"):
        parse_objects("t,x")
    with pytest.raises(ValueError, match="unknown novel object 'r'"):
        novel_graph("r")
    assert BASE.extended(()) is BASE and NOVEL.extended("t") is NOVEL


# -- goal sets ------------------------------------------------------------------------------------
def test_transfer_goal_set() -> None:
    goals = parse_goal_set(NOVEL, "transfer")
    assert [NOVEL.name(i) for i in goals] == list(TRANSFER_GOALS)
    assert len(goals) == 4
    assert all(NOVEL.height(i) == 3 and NOVEL.is_end_goal(i, 3) for i in goals)
    assert all(NOVEL.is_novel(i) for i in goals)
    kinds = {k for i in goals for k in NOVEL.block_kinds(i)}
    assert {"small_roof", "cylinder"} <= kinds
    with pytest.raises(ValueError, match="needs the novel object"):
        parse_goal_set(BASE, "transfer")


def test_novel_goal_sets() -> None:
    assert parse_goal_set(BASE, "novel5") == []
    three = parse_goal_set(NOVEL, "novel3")
    assert len(three) == 104 - 28
    assert all(NOVEL.is_novel(i) and NOVEL.height(i) <= 3 for i in three)
    assert len(parse_goal_set(NOVEL, "novel5")) == 968 - 124


# -- the abstraction ------------------------------------------------------------------------------
def on(kind: str, dy: float = 0.0, layer: int = 0, dx: float = 0.0) -> g.BlockPose:
    """A block resting in ``layer`` at an offset from the platform centre."""
    z = g.PLATFORM_TOP + layer * g.LAYER_HEIGHT + g.shape(kind).half_height
    return g.block_pose(kind, XC + dx, YC + dy, z)


def two(kind: str, angle: float = 0.0, dist: float = 2 * D, dx: float = 0.0, layer: int = 0):
    """Two blocks ``dist`` apart about (XC + dx, YC), their offset at ``angle`` to y."""
    hx, hy = dist / 2 * np.sin(angle), dist / 2 * np.cos(angle)
    return [on(kind, -hy, layer, dx - hx), on(kind, hy, layer, dx + hx)]


def reads(blocks: list[g.BlockPose], name: str, flag: bool = False, graph: GoalGraph = NOVEL):
    reading = read_structure(graph, blocks)
    assert reading.state == AbstractState(graph.index(name), flag), reading.reason
    return reading


def test_shapes_take_a_cubes_place() -> None:
    small, roof, cube = g.shape("small_roof"), g.shape("roof"), g.shape("cube")
    assert small.size[:2] == cube.size[:2] and small.size[2] <= roof.size[2]
    assert np.prod(small.size) < np.prod(roof.size)
    assert g.shape("cylinder").size == cube.size


@pytest.mark.parametrize("k", ["t", "y"])
def test_single_and_pair_at_layer_0(k: str) -> None:
    kind = PAIRS[k]
    reads([on(kind, -0.001)], f"{k}__")
    reads([on(kind, 0.001, dx=0.02)], f"__{k}")
    reads(two(kind), f"{k}_{k}")
    reads([*two(kind), on("cube", 0.04)], "___", flag=True)


@pytest.mark.parametrize("k", ["t", "y"])
@pytest.mark.parametrize(
    ("dist", "ok"), [(0.0329, False), (0.0331, True), (0.0674, True), (0.0676, False)]
)
def test_pair_distance_window(k: str, dist: float, ok: bool) -> None:
    reading = reads(two(PAIRS[k], dist=dist), f"{k}_{k}" if ok else "___", flag=not ok)
    assert ok or "apart" in reading.reason


@pytest.mark.parametrize("k", ["t", "y"])
@pytest.mark.parametrize(("angle", "ok"), [(0.39, True), (0.41, False), (-0.39, True)])
def test_pair_angle(k: str, angle: float, ok: bool) -> None:
    reading = reads(two(PAIRS[k], angle), f"{k}_{k}" if ok else "___", flag=not ok)
    assert ok or "rad" in reading.reason


@pytest.mark.parametrize("k", ["t", "y"])
def test_single_above_a_brick_at_least_half_b_from_its_centre(k: str) -> None:
    kind = PAIRS[k]
    reads([on("brick"), on(kind, -0.0155, 1)], f"_b_,{k}__")
    close = reads([on("brick"), on(kind, -0.0145, 1)], "_b_", flag=True)
    assert "centre of the block below" in close.reason
    reads([on("brick"), on(kind, 0.011, 1, dx=0.011)], f"_b_,__{k}")
    reads([on("brick"), on(kind, 0.010, 1, dx=0.010)], "_b_", flag=True)


@pytest.mark.parametrize("k", ["t", "y"])
@pytest.mark.parametrize("below", ["c", "y"])
def test_single_and_pair_above_a_pair_within_quarter_b(k: str, below: str) -> None:
    kind, base = PAIRS[k], two(PAIRS[below])
    row = f"{below}_{below}"
    reads([*base, on(kind, -D + 0.0074, 1)], f"{row},{k}__")
    far = reads([*base, on(kind, -D + 0.0076, 1)], row, flag=True)
    assert "from the pair below" in far.reason
    reads([*base, on(kind, D, 1, dx=-0.0074)], f"{row},__{k}")
    reads([*base, on(kind, D, 1, dx=-0.0076)], row, flag=True)
    reads([*base, on(kind, -D, 1), on(kind, D + 0.0074, 1)], f"{row},{k}_{k}")
    reads([*base, on(kind, -D, 1), on(kind, D + 0.0076, 1)], row, flag=True)


def test_a_cylinder_pair_supports_like_a_cube_pair() -> None:
    cylinders = two("cylinder")
    reads([*cylinders, *two("cube", layer=1)], "y_y,c_c")
    reads([*cylinders, on("brick", 0.0, 1, dx=0.014)], "y_y,_b_")
    reads([*cylinders, on("brick", 0.0, 1, dx=0.016)], "y_y", flag=True)
    # at layer 0 the pair sets the footprint, yaw included
    turned = two("cylinder", 0.3, dx=0.016)
    reads([*turned, on("roof", layer=1, dx=0.016)], "y_y,_r_")
    reads([*turned, on("roof", layer=1)], "y_y", flag=True)
    # a cylinder pair on a brick needs only distance and angle
    reads([on("brick"), *two("cylinder", dx=0.01, layer=1)], "_b_,y_y")
    five = [block for k in range(5) for block in two("cylinder", layer=k)]
    reads(five, "y_y,y_y,y_y,y_y,y_y")


def test_nothing_is_read_above_a_small_roof() -> None:
    for row in (two("small_roof"), [on("small_roof", -D)]):
        name = "t_t" if len(row) == 2 else "t__"
        stop = reads([*row, on("cube", -D, 1)], name, flag=True)
        assert "not buildable" in stop.reason
    reads([on("brick"), *two("small_roof", layer=1)], "_b_,t_t")


def test_layer_of_a_small_roof() -> None:
    # layer = round((z - 0.025) / 0.03): a small roof resting on layer k is read in layer k
    assert [g.layer_of(on("small_roof", layer=k).position[2]) for k in range(5)] == [0, 1, 2, 3, 4]
    low = g.block_pose("small_roof", XC, YC - D, 0.0399)
    high = g.block_pose("small_roof", XC, YC - D, 0.0401)
    reads([low], "t__")
    assert "layer 1 is empty" in reads([high], "___", flag=True).reason


def test_mixed_kinds_and_graphs_without_the_object() -> None:
    mixed = reads([on("cube", -D), on("cylinder", D)], "___", flag=True)
    assert "two kinds" in mixed.reason
    reads([on("small_roof", -D), on("cylinder", D)], "___", flag=True)
    for graph, blocks in ((BASE, two("small_roof")), (novel_graph("y"), two("small_roof"))):
        reading = read_structure(graph, blocks)
        assert reading.state == AbstractState(0, True) and "no layer" in reading.reason
    assert abstract_state(novel_graph("t"), [on("cylinder", -D)]) == AbstractState(0, True)
    # a centred small roof is not a layer: the small roof is placed like a cube
    reads([on("brick"), on("small_roof", 0.0, 1)], "_b_", flag=True)


# -- the oracle ------------------------------------------------------------------------------------
def test_build_plan_places_the_left_small_roof_first() -> None:
    plan = build_plan(NOVEL, NOVEL.index("_b_,t_t"))
    assert plan == [
        Target("brick", "centre", 0, NOVEL.index("_b_")),
        Target("small_roof", "left", 1, NOVEL.index("_b_,t__")),
        Target("small_roof", "right", 1, NOVEL.index("_b_,t_t")),
    ]


@pytest.mark.parametrize(
    "name",
    [
        *TRANSFER_GOALS,
        "t__",
        "y_y,t_t",
        "c_c,_b_,y_y,_b_,_r_",
        "y_y,y_y,c_c,y_y,t_t",
        "_b_,y_y,_b_,y_y,y__",
    ],
)
def test_oracle_builds_novel_goals(name: str) -> None:
    goal = NOVEL.index(name)
    with BlockEnv(NOVEL, seed=5) as env:
        oracle = Oracle(env)
        for _ in range(2):
            result = oracle.run(goal)
            assert result.success, env.reading().reason
            assert result.disagreements == 0 and result.failed_picks == 0
            assert result.steps == 2 * NOVEL.num_blocks(goal)
