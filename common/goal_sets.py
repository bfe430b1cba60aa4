"""Named sets of goals for the command line: ``all``, ``h3``, ``end5``, or structure names.

``all`` is the 124 goals, ``h<N>`` the goals up to height N, ``end<N>`` the end goals of
Λ_N; anything else is a list of structure names separated by ``;`` or whitespace (a
name itself contains commas, e.g. ``c_c,_b_;_b_,_r_``).
"""

from __future__ import annotations

import re

from common.goal_graph import GoalGraph, StructureError


def parse_goal_set(graph: GoalGraph, text: str) -> list[int]:
    """Goal indices named by ``text``; raises ValueError explaining a bad set."""
    spec = text.strip()
    if spec == "all":
        return graph.goals()
    if match := re.fullmatch(r"(h|end)(\d+)", spec):
        kind, h = match.group(1), int(match.group(2))
        if not 1 <= h <= graph.max_height:
            raise ValueError(f"goal set {spec!r}: height must be in 1..{graph.max_height}")
        return graph.goals(h) if kind == "h" else graph.end_goals(h)
    names = [n for n in re.split(r"[;\s]+", spec) if n]
    if not names:
        raise ValueError("goal set is empty: use all, h<N>, end<N> or structure names")
    goals = []
    for name in names:
        try:
            index = graph.index(name)
        except StructureError as exc:
            raise ValueError(f"goal set {spec!r}: {exc}") from None
        if not graph.is_goal(index):
            raise ValueError(f"goal set {spec!r}: {name!r} is not a goal (root or right cube)")
        goals.append(index)
    return goals
