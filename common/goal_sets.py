"""Named sets of goals for the command line: ``all``, ``h3``, ``end5``, ``novel3``,
``transfer``, or structure names.

``all`` is every goal of the graph (the paper's 124), ``h<N>`` the goals up to height N,
``end<N>`` the end goals of Λ_N, ``novel<N>`` the goals up to height N that hold a novel
object (none in the paper's graph); a name of ``NAMED_GOAL_SETS`` is that list of
structures; anything else is a list of structure names separated by ``;`` or whitespace
(a name itself contains commas, e.g. ``c_c,_b_;_b_,_r_``).
"""

from __future__ import annotations

import re

from common.goal_graph import GoalGraph, StructureError

TRANSFER_GOALS = ("c_c,_b_,t_t", "_b_,c_c,t_t", "_b_,_b_,y_y", "c_c,c_c,y_y")
"""The transfer experiment's end goals (the paper's "Transfer to Novel Structures"): four
height-3 end goals whose first two layers are base objects and whose top is novel, two
small roofs or two cylinders; they need the graph extended with ``t,y``."""

NAMED_GOAL_SETS: dict[str, tuple[str, ...]] = {"transfer": TRANSFER_GOALS}


def parse_goal_set(graph: GoalGraph, text: str) -> list[int]:
    """Goal indices named by ``text``; raises ValueError explaining a bad set."""
    spec = text.strip()
    if spec == "all":
        return graph.goals()
    if match := re.fullmatch(r"(h|end|novel)(\d+)", spec):
        kind, h = match.group(1), int(match.group(2))
        if not 1 <= h <= graph.max_height:
            raise ValueError(f"goal set {spec!r}: height must be in 1..{graph.max_height}")
        if kind == "novel":
            return [i for i in graph.goals(h) if graph.is_novel(i)]
        return graph.goals(h) if kind == "h" else graph.end_goals(h)
    names = list(NAMED_GOAL_SETS.get(spec, ())) or [n for n in re.split(r"[;\s]+", spec) if n]
    if not names:
        raise ValueError(
            "goal set is empty: use all, h<N>, end<N>, novel<N>,"
            f" {', '.join(NAMED_GOAL_SETS)} or structure names"
        )
    goals = []
    for name in names:
        try:
            index = graph.index(name)
        except StructureError as exc:
            raise ValueError(f"goal set {spec!r}: {exc}") from None
        if not graph.is_goal(index):
            why = "the root, or a right block alone in a layer"
            raise ValueError(f"goal set {spec!r}: {name!r} is not a goal ({why})")
        goals.append(index)
    return goals
