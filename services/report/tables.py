"""Final results: per series and height, and per end goal of Λ_H (the paper's structure
table), as data, markdown and a heatmap. A run still training counts with its latest
evaluation."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from common.goal_graph import GoalGraph
from services.report.runs import RunRecord, group_runs, seeds_caption
from services.report.stats import MeanStd, mean_std


@dataclass(frozen=True)
class FinalRow:
    """Final evaluation of one series at one max height, over its runs."""

    label: str
    max_height: int
    runs: int
    finished: int
    env_steps: MeanStd
    success: MeanStd | None  # None while no run has evaluated
    progress: MeanStd | None


@dataclass(frozen=True)
class GoalRow:
    """One end goal: final success per series (absent where no run evaluated it)."""

    goal: int
    name: str
    height: int
    cells: dict[str, MeanStd]


@dataclass(frozen=True)
class GoalTable:
    """Final success per evaluated goal of the runs of max height H, rows by goal height
    then graph index."""

    max_height: int
    seeds: dict[str, tuple[int, ...]]  # the seeds of each series' runs, in column order
    rows: tuple[GoalRow, ...]

    def as_dict(self) -> dict[str, object]:
        """Plain data for JSON."""
        return {
            "max_height": self.max_height,
            "seeds": {k: list(v) for k, v in self.seeds.items()},
            "goals": [
                {
                    "goal": r.goal,
                    "name": r.name,
                    "height": r.height,
                    "success": {k: v.as_dict() for k, v in r.cells.items()},
                }
                for r in self.rows
            ],
        }


def final_rows(runs: Sequence[RunRecord], group_by: str = "method") -> list[FinalRow]:
    """One row per (series, max height), by height then label."""
    rows = []
    for (label, h), group in group_runs(runs, group_by).items():
        finals = [r.final for r in group if r.final is not None]
        rows.append(
            FinalRow(
                label=label,
                max_height=h,
                runs=len(group),
                finished=sum(r.finished for r in group),
                env_steps=mean_std([float(r.env_steps) for r in group]),
                success=mean_std([f.success for f in finals]) if finals else None,
                progress=mean_std([f.progress for f in finals]) if finals else None,
            )
        )
    return rows


def goal_tables(
    runs: Sequence[RunRecord], graph: GoalGraph, group_by: str = "method"
) -> list[GoalTable]:
    """One table per max height among ``runs``: the goals its runs are evaluated on (Λ_H's
    end goals, or their ``run.goal_set``), named in ``graph``, x series."""
    groups = group_runs(runs, group_by)
    tables = []
    for h in sorted({h for _, h in groups}):
        here = {label: group for (label, gh), group in groups.items() if gh == h}
        names = {name for group in here.values() for r in group for name in r.eval_goals}
        goals = sorted((graph.index(n) for n in names), key=lambda g: (graph.height(g), g))
        rows = []
        for goal in goals:
            name = graph.name(goal)
            cells = {}
            for label, group in here.items():
                values = [
                    r.final.per_goal[name]
                    for r in group
                    if r.final is not None and name in r.final.per_goal
                ]
                if values:
                    cells[label] = mean_std(values)
            rows.append(GoalRow(goal, name, graph.height(goal), cells))
        seeds = {k: tuple(r.seed for r in v) for k, v in here.items()}
        tables.append(GoalTable(h, seeds, tuple(rows)))
    return tables


def final_markdown(rows: Sequence[FinalRow]) -> str:
    """The final-results table in markdown."""
    lines = [
        "| series | H | runs | finished | env steps (mean) | success | progress |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        success = r.success.percent() if r.success else "no evaluation yet"
        progress = r.progress.percent() if r.progress else "-"
        lines.append(
            f"| {r.label} | {r.max_height} | {r.runs} | {r.finished}/{r.runs} "
            f"| {r.env_steps.mean:,.0f} | {success} | {progress} |"
        )
    return "\n".join(lines) + "\n"


def goal_markdown(table: GoalTable, pictures: Mapping[str, str] | None = None) -> str:
    """The per-goal table in markdown: one row per end goal, grouped by goal height (the
    height is written on each group's first row), one column per series; ``pictures``
    maps goal names to image paths for a thumbnail column."""
    labels = list(table.seeds)
    head = ["height", "goal", *(["picture"] if pictures else [])]
    head += [f"{label} ({seeds_caption(table.seeds[label])})" for label in labels]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    last_height = None
    for row in table.rows:
        cells = [str(row.height) if row.height != last_height else "", f"`{row.name}`"]
        last_height = row.height
        if pictures:
            src = pictures.get(row.name)
            cells.append(f'<img src="{src}" width="64" alt="{row.name}">' if src else "")
        cells += [row.cells[k].percent() if k in row.cells else "-" for k in labels]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def plot_goal_table(table: GoalTable, path: Path) -> Path:
    """Write the per-goal table as a heatmap of mean success (goals x series) with
    mean ± std written in each cell."""
    labels = list(table.seeds)
    rows = table.rows
    values = np.full((len(rows), len(labels)), np.nan)
    for i, row in enumerate(rows):
        for j, label in enumerate(labels):
            if label in row.cells:
                values[i, j] = row.cells[label].mean
    fig = Figure(figsize=(3.0 + 1.7 * len(labels), 1.6 + 0.34 * len(rows)), layout="constrained")
    ax = fig.subplots()
    image = ax.imshow(
        np.ma.masked_invalid(values), cmap="RdYlGn", vmin=0.0, vmax=1.0, aspect="auto"
    )
    for i, row in enumerate(rows):
        for j, label in enumerate(labels):
            cell = row.cells.get(label)
            text = f"{100 * cell.mean:.0f} ± {100 * cell.std:.0f}%" if cell else "-"
            ax.text(j, i, text, ha="center", va="center", fontsize=8)
    ax.set_xticks(range(len(labels)), [f"{k}\n({seeds_caption(table.seeds[k])})" for k in labels])
    ax.xaxis.tick_top()
    ax.set_yticks(range(len(rows)), [f"h{r.height}  {r.name}" for r in rows])
    for tick in ax.get_yticklabels():
        tick.set_family("monospace")
    for i in range(1, len(rows)):
        if rows[i].height != rows[i - 1].height:
            ax.axhline(i - 0.5, color="black", linewidth=1)
    fig.colorbar(image, ax=ax, label="mean success", shrink=0.8)
    ax.set_title(f"Λ{table.max_height}: final success per end goal (mean ± std over seeds)")
    fig.savefig(path, dpi=110)
    return path
