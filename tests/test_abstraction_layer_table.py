"""The layer table of the graph: each structure's layer types, none above the top."""

from __future__ import annotations

import numpy as np

from common.goal_graph import default_graph, novel_graph

GRAPH = default_graph()


def test_layer_table_gives_each_layer_its_type_and_none_above_the_top() -> None:
    table = GRAPH.layer_table
    assert table.shape == (156, 5) and table.dtype == np.int64
    assert list(GRAPH.layers) == ["c__", "__c", "c_c", "_b_", "_r_"]
    assert table[GRAPH.index("c_c,_b_")].tolist() == [3, 4, 0, 0, 0]
    assert table[GRAPH.index("c_c,c_c,c__")].tolist() == [3, 3, 1, 0, 0]
    assert table[GRAPH.root].tolist() == [0, 0, 0, 0, 0]
    heights = np.array([GRAPH.height(i) for i in range(len(GRAPH))])
    assert np.array_equal((table > 0).sum(1), heights)
    assert np.array_equal(table[:, 1:] > 0, (table[:, 1:] > 0) & (table[:, :-1] > 0))
    novel = novel_graph("t,y")
    assert np.array_equal(novel.layer_table[: len(GRAPH)], table)  # old indices keep theirs
    y_pair = list(novel.layers).index("y_y") + 1
    assert novel.layer_table[novel.index("y_y,t__")].tolist()[:1] == [y_pair]
