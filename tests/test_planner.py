"""The planner: shortest one-block paths, canonical left-cube-first, explicit no-path."""

from __future__ import annotations

import pytest

from common.goal_graph import AbstractState, default_graph
from services.planner.search import NoPathError, Planner

GRAPH = default_graph()
PLANNER = Planner(GRAPH)


def names(path):
    return [GRAPH.name(i) for i in path]


def test_canonical_plan_from_root():
    goal = GRAPH.index("c_c,_b_,_r_")
    assert names(PLANNER.plan(GRAPH.root, goal)) == ["c__", "c_c", "c_c,_b_", "c_c,_b_,_r_"]
    assert PLANNER.next_subgoal(AbstractState(GRAPH.root), goal) == GRAPH.index("c__")


def test_every_goal_path_is_a_chain_of_edges_with_optimal_length():
    edges = set(GRAPH.edges)
    for goal in GRAPH.goals():
        path = PLANNER.plan(GRAPH.root, goal)
        assert len(path) == GRAPH.num_blocks(goal)
        chain = [GRAPH.root, *path]
        assert all((a, b) in edges for a, b in zip(chain, chain[1:], strict=False))
        assert all("__c" not in GRAPH.structures[i] for i in path)


def test_every_end_goal_is_reachable_from_the_root():
    for h in range(1, 6):
        for goal in GRAPH.end_goals(h):
            assert PLANNER.is_reachable(GRAPH.root, goal)


def test_plan_from_an_intermediate_state_and_from_a_right_cube():
    goal = GRAPH.index("c_c,c_c")
    assert names(PLANNER.plan(GRAPH.index("c_c,__c"), goal)) == ["c_c,c_c"]
    assert names(PLANNER.plan(GRAPH.index("__c"), goal)) == ["c_c", "c_c,c__", "c_c,c_c"]
    assert PLANNER.plan(goal, goal) == []
    assert PLANNER.next_subgoal(goal, goal) == goal


def test_no_path_after_a_wrong_block_is_explicit():
    goal = GRAPH.index("c_c,_b_")
    with pytest.raises(NoPathError, match="cannot be reached from '_b_'"):
        PLANNER.plan(GRAPH.index("_b_"), goal)
    assert not PLANNER.is_reachable(GRAPH.index("_r_"), goal)


def test_no_path_from_a_cluttered_platform():
    with pytest.raises(NoPathError, match="cluttered"):
        PLANNER.next_subgoal(AbstractState(GRAPH.root, True), GRAPH.index("_b_"))


def test_bad_indices_raise_value_error():
    with pytest.raises(ValueError, match="goal index 999"):
        PLANNER.plan(0, 999)


def test_novel_objects_are_planned_through_the_extension():
    ext = default_graph().extended()
    path = Planner(ext).plan(ext.root, ext.index("c_c,_b_,y_y,_b_,_r_"))
    assert [ext.name(i) for i in path][3:5] == ["c_c,_b_,y__", "c_c,_b_,y_y"]
