"""The goal graph: counts from docs/reference.md, indices, names, encodings, novel objects."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.goal_graph import AbstractState, GoalGraph, StructureError, default_graph
from common.graph_stats import graph_stats

GRAPH = default_graph()


def test_counts_match_the_paper():
    stats = graph_stats(GRAPH)
    assert stats["structures"] == 156
    assert stats["edges"] == 186
    assert stats["goals"] == 124
    assert stats["end_goals"] == 63
    assert stats["goals_by_height"] == [4, 8, 16, 32, 64]
    assert stats["goals_by_max_height"] == [4, 12, 28, 60, 124]
    assert stats["end_goals_by_max_height"] == [3, 7, 15, 31, 63]
    assert stats["mean_path_length_end_goals"] == 6.63
    assert (stats["min_path_length_end_goals"], stats["max_path_length_end_goals"]) == (1, 10)
    assert GRAPH.state_size == 157 and 2 * GRAPH.state_size == 314


def test_structures_per_height_are_5_10_20_40_80():
    per_height = [sum(1 for i in range(len(GRAPH)) if GRAPH.height(i) == h) for h in range(6)]
    assert per_height == [1, 5, 10, 20, 40, 80]


@pytest.mark.parametrize(
    ("h", "structures", "edges", "end_goals"),
    [(1, 6, 6, 3), (2, 16, 18, 7), (3, 36, 42, 15), (4, 76, 90, 31)],
)
def test_restricted_stats(h, structures, edges, end_goals):
    stats = graph_stats(GRAPH, h)
    assert (stats["structures"], stats["edges"], stats["end_goals"]) == (
        structures,
        edges,
        end_goals,
    )


def test_lambda_1_and_2_end_goals_by_name():
    assert [GRAPH.name(i) for i in GRAPH.end_goals(1)] == ["c_c", "_b_", "_r_"]
    assert [GRAPH.name(i) for i in GRAPH.end_goals(2)] == [
        "_r_",
        "c_c,c_c",
        "c_c,_b_",
        "c_c,_r_",
        "_b_,c_c",
        "_b_,_b_",
        "_b_,_r_",
    ]


def test_indices_are_stable_and_documented_order():
    assert GRAPH.name(0) == "___"
    assert [GRAPH.name(i) for i in range(1, 6)] == ["c__", "__c", "c_c", "_b_", "_r_"]
    assert GRAPH.index("c_c,_b_,_r_") == GRAPH.index(("c_c", "_b_", "_r_"))
    keys = [(GRAPH.height(i), GRAPH.structures[i]) for i in range(len(GRAPH))]
    assert [k[0] for k in keys] == sorted(k[0] for k in keys)


def test_every_edge_adds_exactly_one_block():
    for a, b in GRAPH.edges:
        assert GRAPH.num_blocks(b) == GRAPH.num_blocks(a) + 1
        assert GRAPH.height(b) - GRAPH.height(a) in (0, 1)


def test_goals_exclude_root_and_right_cubes():
    goals = set(GRAPH.goals())
    assert 0 not in goals
    for i in range(len(GRAPH)):
        has_right = "__c" in GRAPH.structures[i]
        assert (i in goals) == (i != 0 and not has_right)


@pytest.mark.parametrize(
    ("name", "why"),
    [
        ("c_x", "unknown layer 'c_x'"),
        ("c_c,,_b_", "layer 2 is empty"),
        ("_r_,_b_", "nothing can stand on '_r_'"),
        ("c__,_b_", "not buildable"),
        ("_b_,_b_,_b_,_b_,_b_,_b_", "exceed the height limit of 5"),
        ("y_y", "unknown layer 'y_y'"),
        ("c_c,t_t", "'t_t' needs the novel object 't'"),
    ],
)
def test_malformed_or_impossible_names_say_why(name, why):
    with pytest.raises(StructureError, match=why.replace("(", r"\(")):
        GRAPH.index(name)


def test_names_round_trip():
    for i in range(len(GRAPH)):
        assert GRAPH.index(GRAPH.name(i)) == i


@given(st.integers(0, 155), st.booleans(), st.integers(0, 155), st.booleans())
def test_encoding_round_trips(s, flag, g, gflag):
    state, goal = AbstractState(s, flag), AbstractState(g, gflag)
    vec = GRAPH.encode_pair(state, goal)
    assert vec.shape == (314,) and vec.dtype == np.float32
    assert vec.sum() == 2 + flag + gflag
    assert GRAPH.decode_pair(vec) == (state, goal)


def test_many_pairs_encode_as_one_pair_each():
    rng = np.random.default_rng(0)
    structures = rng.integers(len(GRAPH), size=64)
    flags = rng.random(64) < 0.5
    goals = rng.integers(len(GRAPH), size=64)
    rows = GRAPH.encode_pairs(structures, flags, goals)
    one_by_one = [
        GRAPH.encode_pair(AbstractState(int(s), bool(f)), int(g))
        for s, f, g in zip(structures, flags, goals, strict=True)
    ]
    assert rows.dtype == np.float32 and np.array_equal(rows, np.stack(one_by_one))


def test_decode_rejects_non_one_hot():
    bad = np.zeros(GRAPH.state_size, dtype=np.float32)
    with pytest.raises(ValueError, match="not a one-hot"):
        GRAPH.decode_state(bad)
    with pytest.raises(ValueError, match="shape"):
        GRAPH.decode_state(np.zeros(3))


def test_end_goals_have_no_outgoing_edge_within_their_height():
    for h in range(1, 6):
        sub = GoalGraph(max_height=h)
        for i in GRAPH.end_goals(h):
            assert GRAPH.structures[i] in sub.structures
            assert sub.children(sub.index(GRAPH.structures[i])) == []


def test_progress_counts_correct_blocks_bottom_up():
    goal = GRAPH.index("c_c,c_c,_r_")
    assert GRAPH.correct_blocks(GRAPH.index("c_c,c__"), goal) == 3
    assert GRAPH.correct_blocks(GRAPH.index("c_c,__c"), goal) == 3
    assert GRAPH.correct_blocks(GRAPH.index("_b_"), goal) == 0
    assert GRAPH.progress(AbstractState(GRAPH.index("c_c,c_c,_r_")), goal) == 1.0
    assert GRAPH.progress(AbstractState(GRAPH.index("c_c"), True), goal) == 0.0


def test_novel_extension_keeps_every_index():
    ext = GRAPH.extended()
    assert ext.objects == ("t", "y") and GRAPH.objects == ()
    assert ext.structures[: len(GRAPH)] == GRAPH.structures
    assert len(ext) > len(GRAPH)
    new = ext.index("c_c,_b_,y_y,_b_,_r_")
    assert new >= len(GRAPH)
    kinds = ["cube", "cube", "brick", "cylinder", "cylinder", "brick", "roof"]
    assert ext.block_kinds(new) == kinds
    assert ext.is_end_goal(ext.index("c_c,t_t"))
    assert not ext.is_end_goal(ext.index("c_c,t__"))
    assert not ext.is_goal(ext.index("__y")) and not ext.is_goal(ext.index("__t"))
    assert ext.index("c_c,_r_") == GRAPH.index("c_c,_r_")
    # every base structure keeps its index, and t,y keeps every index of t alone
    only_t = GRAPH.extended("t")
    for i in range(len(GRAPH)):
        assert only_t.index(GRAPH.structures[i]) == ext.index(GRAPH.structures[i]) == i
    assert ext.structures[: len(only_t)] == only_t.structures
    assert GRAPH.extended("y,t").structures == GRAPH.extended("t,y").structures
    # an extension of the extension keeps both generations of indices
    assert ext.extended(()).structures == ext.structures
    assert only_t.extended("y").structures == ext.structures


def test_the_height_table_counts_layers_and_a_state_label_names_the_flag() -> None:
    graph = default_graph()
    heights = graph.height_table
    assert heights.dtype == np.int64 and heights.shape == (len(graph),)
    # The root, 5 one-layer structures (partial layers included), then twice as many a layer.
    assert [int((heights == h).sum()) for h in range(6)] == [1, 5, 10, 20, 40, 80]
    assert all(heights[i] == graph.height(i) for i in range(len(graph)))
    brick = graph.index("c_c,_b_")
    assert graph.state_label(AbstractState(brick)) == "c_c,_b_"
    assert graph.state_label(AbstractState(brick, True)) == "c_c,_b_ (flagged)"
