"""`gspl report`: figures and a markdown report from run folders or experiment folders."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from services.cli.out_paths import out_folder

INPUTS_HELP = (
    "Run folders (runs/NAME/) or folders searched recursively for them "
    "(a folder with config.toml and metrics.jsonl is a run)."
)
GROUP_HELP = "Series of the curves and tables: method (run.method) or name (run name less -sN)."


def report(
    inputs: Annotated[list[Path], typer.Argument(help=INPUTS_HELP, show_default=False)],
    out: Annotated[
        Path | None, typer.Option("--out", help="Output folder (default: FIRST_INPUT/report).")
    ] = None,
    group_by: Annotated[str, typer.Option("--group-by", help=GROUP_HELP)] = "method",
    structures: Annotated[
        bool,
        typer.Option(
            "--structures/--no-structures",
            help="Render each end goal in PyBullet (built once, cached in OUT/structures/).",
        ),
    ] = True,
    as_json: Annotated[
        bool, typer.Option("--json", help="Print the aggregated numbers as one JSON object.")
    ] = False,
) -> None:
    """Learning curves, per-goal tables and goal pictures of runs, written as PNGs and
    report.md; run it again to redraw from what the run folders hold now."""
    from services.report.build import make_report
    from services.report.runs import GROUP_BY, ReportError, load_runs

    if group_by not in GROUP_BY:
        typer.echo(f"error: --group-by must be one of {', '.join(GROUP_BY)}", err=True)
        raise typer.Exit(2)
    if out is not None:
        out_folder(out)
    try:
        runs = load_runs(inputs)
    except ReportError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    folder = out if out is not None else out_folder(inputs[0] / "report")
    result = make_report(runs, folder, group_by, structures)
    if as_json:
        typer.echo(json.dumps(result.summary()))
        return
    finished = sum(r.finished for r in runs)
    typer.echo(f"{len(runs)} runs ({finished} finished, {len(runs) - finished} training)")
    for row in result.finals:
        success = row.success.percent() if row.success else "no evaluation yet"
        typer.echo(f"  {row.label} H={row.max_height}: success {success}")
    for path in result.figures.values():
        typer.echo(f"wrote {path}")
    typer.echo(f"wrote {result.markdown}")
