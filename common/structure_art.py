"""Text drawings of structures for the terminal (`gspl graph show`)."""

from __future__ import annotations

from common.goal_graph import GoalGraph

CELL = {
    "c__": "[##]      ",
    "__c": "      [##]",
    "c_c": "[##]  [##]",
    "_b_": "[########]",
    "_r_": " /######\\ ",
    "y__": "(##)      ",
    "__y": "      (##)",
    "y_y": "(##)  (##)",
    "t__": "/##\\      ",
    "__t": "      /##\\",
    "t_t": "/##\\  /##\\",
}
PLATFORM = "=============="


def draw(graph: GoalGraph, index: int) -> str:
    """A drawing of the structure, top layer first, standing on the platform."""
    rows = []
    for name in reversed(graph.structures[index]):
        art = CELL.get(name, f"[{name:^8}]")
        rows.append(f"  {art}  {name}")
    rows.append(PLATFORM + ("  (empty platform)" if not graph.structures[index] else ""))
    return "\n".join(rows)
