"""Summary figures of the goal graph (what `gspl graph stats` prints)."""

from __future__ import annotations

from typing import Any

from common.goal_graph import GoalGraph


def graph_stats(graph: GoalGraph, max_height: int | None = None) -> dict[str, Any]:
    """Counts of structures, edges, goals and end goals up to ``max_height``.

    ``objects`` names the graph's novel objects (empty for the paper's graph) and
    ``novel_goals`` counts the goals that hold one.

    Path lengths are the optimal number of block placements from the empty platform,
    which equals the number of blocks of a structure since every edge adds one.
    """
    h = graph.max_height if max_height is None else max_height
    if not 1 <= h <= graph.max_height:
        raise ValueError(f"max height must be in 1..{graph.max_height}, got {h}")
    inside = [i for i in range(len(graph)) if graph.height(i) <= h]
    inside_set = set(inside)
    edges = [(a, b) for a, b in graph.edges if a in inside_set and b in inside_set]
    end_goals = graph.end_goals(h)
    lengths = [graph.num_blocks(i) for i in end_goals]
    heights = range(1, h + 1)
    goals = graph.goals(h)
    return {
        "objects": ",".join(graph.objects),
        "max_height": h,
        "structures": len(inside),
        "edges": len(edges),
        "goals": len(goals),
        "novel_goals": sum(graph.is_novel(i) for i in goals),
        "end_goals": len(end_goals),
        "state_size": graph.state_size,
        "goals_by_height": [sum(1 for i in goals if graph.height(i) == k) for k in heights],
        "goals_by_max_height": [len(graph.goals(k)) for k in heights],
        "end_goals_by_max_height": [len(graph.end_goals(k)) for k in heights],
        "mean_path_length_end_goals": round(sum(lengths) / len(lengths), 2),
        "min_path_length_end_goals": min(lengths),
        "max_path_length_end_goals": max(lengths),
    }
