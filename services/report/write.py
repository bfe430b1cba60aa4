"""The markdown of a report: the runs, the figures and the tables."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path

from services.report.runs import RunRecord
from services.report.tables import FinalRow, GoalTable, final_markdown, goal_markdown


def run_status(run: RunRecord) -> str:
    """``finished``, or ``training`` with the share of the budget done."""
    if run.finished:
        return "finished"
    return f"training ({100 * run.env_steps / max(run.budget, 1):.0f}% of budget)"


def _final_cell(run: RunRecord, key: str) -> str:
    final = run.final
    if final is None:
        return "no evaluation yet"
    value = f"{100 * getattr(final, key):.1f}%"
    return value if run.finished else f"{value} (latest, at {final.env_steps:,})"


def runs_markdown(runs: Sequence[RunRecord]) -> str:
    """The table of runs included: name, method, H, seed, env steps, status, final figures.

    The folder column holds the run folder's own name, never a path: a path to an input
    (absolute, or relative to the report's folder with ``..``) would tie the report to one machine's
    file tree and outlive the inputs it names."""
    lines = [
        "| run | method | H | seed | env steps | budget | status | success | progress | folder |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        folder = r.path.name
        lines.append(
            f"| {r.name} | {r.method} | {r.max_height} | {r.seed} | {r.env_steps:,} "
            f"| {r.budget:,} | {run_status(r)} | {_final_cell(r, 'success')} "
            f"| {_final_cell(r, 'progress')} | `{folder}` |"
        )
    return "\n".join(lines) + "\n"


def report_markdown(
    runs: Sequence[RunRecord],
    out: Path,
    figures: Mapping[str, Path],
    finals: Sequence[FinalRow],
    tables: Sequence[GoalTable],
    pictures: Mapping[str, str],
) -> str:
    """The whole ``report.md``; figure paths are written relative to ``out``."""

    def link(key: str, alt: str) -> str:
        return f"![{alt}]({os.path.relpath(figures[key], out)})\n"

    training = sum(not r.finished for r in runs)
    parts = [
        "# gspl report\n",
        f"{len(runs)} run{'s' if len(runs) != 1 else ''}: {len(runs) - training} finished, "
        f"{training} still training. Run the same `gspl report` again to redraw from what "
        "the run folders hold now.\n",
        "## Runs\n",
        runs_markdown(runs),
        "## Final evaluation\n",
        "Greedy evaluation, mean ± standard deviation over seeds (population, ddof 0); a run "
        "still training counts with its latest evaluation.\n",
        final_markdown(finals),
        "## Learning curves\n",
        "Greedy evaluation success (top) and progress (bottom) against env steps, one column "
        "per max height H: mean over seeds, band ± 1 std. Evaluations of different seeds "
        "less than half an evaluation interval (`eval.every_env_steps`) apart are aligned "
        "into one point, at their mean env steps.\n",
        link("curves", "learning curves"),
        "Training episodes of each run (epsilon-greedy, recent episodes):\n",
        link("training", "training curves"),
    ]
    for table in tables:
        h = table.max_height
        parts += [
            f"## Per-goal success on Λ{h}\n",
            f"Final success per evaluated goal of the Λ{h} runs ({len(table.rows)} goals: "
            "Λ_H's end goals, or the runs' goal set), rows by goal "
            "height, mean ± std over seeds (n = runs that evaluated the goal).\n",
            link(f"per_goal_h{h}", f"per-goal success on Λ{h}"),
            goal_markdown(table, pictures),
        ]
    if "structures" in figures:
        parts += [
            "## Goal structures\n",
            "Each goal built once by the scripted oracle in PyBullet.\n",
            link("structures", "goal structures"),
        ]
    return "\n".join(parts)
