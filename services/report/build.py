"""Make a report: read the runs, draw the figures, write ``report.md``."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.goal_graph import GoalGraph
from services.report.curves import (
    Curve,
    learning_curves,
    plot_learning_curves,
    plot_training,
)
from services.report.runs import RunRecord, report_graph
from services.report.structures import StructureImage, contact_sheet, render_structures
from services.report.tables import FinalRow, GoalTable, final_rows, goal_tables, plot_goal_table
from services.report.write import report_markdown, run_status

STRUCTURES_DIR = "structures"


@dataclass(frozen=True)
class Report:
    """What a report holds and where its files are."""

    out: Path
    runs: list[RunRecord]
    curves: list[Curve]
    finals: list[FinalRow]
    tables: list[GoalTable]
    structures: list[StructureImage]
    figures: dict[str, Path]
    markdown: Path

    def summary(self) -> dict[str, Any]:
        """The aggregated numbers and file paths, as plain JSON data."""
        return {
            "out": str(self.out),
            "markdown": str(self.markdown),
            "figures": {k: str(v) for k, v in self.figures.items()},
            "runs": [
                {
                    "name": r.name,
                    "path": str(r.path),
                    "method": r.method,
                    "max_height": r.max_height,
                    "seed": r.seed,
                    "env_steps": r.env_steps,
                    "budget": r.budget,
                    "finished": r.finished,
                    "status": run_status(r),
                    "final": None
                    if r.final is None
                    else {
                        "env_steps": r.final.env_steps,
                        "success": r.final.success,
                        "progress": r.final.progress,
                        "per_goal": r.final.per_goal,
                    },
                }
                for r in self.runs
            ],
            "curves": [c.as_dict() for c in self.curves],
            "final": [
                {
                    "label": f.label,
                    "max_height": f.max_height,
                    "runs": f.runs,
                    "finished": f.finished,
                    "env_steps": f.env_steps.as_dict(),
                    "success": f.success.as_dict() if f.success else None,
                    "progress": f.progress.as_dict() if f.progress else None,
                }
                for f in self.finals
            ],
            "per_goal": [t.as_dict() for t in self.tables],
            "structures": [
                {"name": s.name, "path": str(s.path), "built": s.built} for s in self.structures
            ],
        }


def make_report(
    runs: Sequence[RunRecord],
    out: Path,
    group_by: str = "method",
    structures: bool = True,
    graph: GoalGraph | None = None,
) -> Report:
    """Draw every figure and write ``report.md`` into ``out`` (made if missing). Goal
    pictures are cached under ``out/structures/``; ``structures=False`` skips them."""
    if not runs:
        raise ValueError("make_report needs at least one run")
    graph = graph if graph is not None else report_graph(runs)
    out.mkdir(parents=True, exist_ok=True)
    curves = learning_curves(runs, group_by)
    finals = final_rows(runs, group_by)
    tables = goal_tables(runs, graph, group_by)
    figures = {
        "curves": plot_learning_curves(curves, out / "curves.png"),
        "training": plot_training(runs, out / "training.png", group_by),
    }
    for table in tables:
        h = table.max_height
        figures[f"per_goal_h{h}"] = plot_goal_table(table, out / f"per_goal_h{h}.png")
    images: list[StructureImage] = []
    if structures:
        goals = list(dict.fromkeys(row.goal for t in tables for row in t.rows))
        goals.sort(key=lambda g: (graph.height(g), g))
        images = render_structures(graph, goals, out / STRUCTURES_DIR)
        figures["structures"] = contact_sheet(images, out / "structures.png")
    pictures = {s.name: os.path.relpath(s.path, out) for s in images}
    markdown = out / "report.md"
    markdown.write_text(report_markdown(runs, out, figures, finals, tables, pictures))
    return Report(out, list(runs), curves, finals, tables, images, figures, markdown)
