"""`gspl experiment FILE.toml`: a grid of runs, its cost first (``--dry-run``: only that)."""

from __future__ import annotations

import json
import logging
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from services.cli.out_paths import out_file
from services.experiment.cost import GridCost, Rates
from services.experiment.grid import Experiment
from services.experiment.runner import CellState, Outcome

log = logging.getLogger(__name__)

FORMULAS = {
    "local": "time = learner + acting + eval (in process: actor and learner take turns)",
    "cluster": "time = max(learner, acting) + eval (the cluster: side by side, acting with "
    "every actor)",
}


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def experiment(
    file: Annotated[Path, typer.Argument(help="Experiment file, e.g. experiments/paper.toml.")],
    dry_run: Annotated[
        bool, typer.Option("--dry-run", "--cost-only", help="Print the cost and exit.")
    ] = False,
    as_json: Annotated[bool, typer.Option("--json", help="Print the cost as JSON.")] = False,
    rates_file: Annotated[
        Path | None,
        typer.Option("--rates", help="Rates saved by --save-rates; missing ones are measured."),
    ] = None,
    save_rates: Annotated[
        Path | None, typer.Option("--save-rates", help="Write the rates used to this file.")
    ] = None,
    cells: Annotated[
        list[str] | None,
        typer.Option("--cells", help="Only the cells whose name matches this glob; repeatable."),
    ] = None,
    no_tui: Annotated[
        bool, typer.Option("--no-tui", help="Plain progress lines instead of live bars.")
    ] = False,
    root: Annotated[
        Path, typer.Option("--root", help="Folder of runs: a cell is <root>/<experiment>/<cell>/.")
    ] = Path("runs"),
    calibrate_updates: Annotated[
        int, typer.Option("--calibrate-updates", min=1, help="Timed updates per learner rate.")
    ] = 2,
    calibrate_steps: Annotated[
        int, typer.Option("--calibrate-steps", min=1, help="Timed env steps per acting rate.")
    ] = 200,
) -> None:
    """Run every cell of a grid (methods x max heights x seeds x variants) one after
    another, skipping finished cells and resuming unfinished ones; first print the grid's
    cost at rates measured on this machine (or read with --rates)."""
    from services.experiment.calibrate import calibrate
    from services.experiment.cost import RatesError, grid_cost
    from services.experiment.grid import ExperimentError, load_experiment
    from services.experiment.runner import plan

    if save_rates is not None:
        out_file(save_rates, "--save-rates")
    try:
        exp = load_experiment(file, cells or ())
        states = plan(exp, root)
        known = Rates.load(rates_file) if rates_file is not None else Rates()
        rates = calibrate(exp, known, calibrate_updates, calibrate_steps, log.info)
        cost = grid_cost(exp, rates)
    except (ExperimentError, RatesError, ValueError) as exc:
        raise _fail(str(exc)) from None
    if save_rates is not None:
        rates.save(save_rates)
    measured = sorted(
        (set(rates.updates_per_s) - set(known.updates_per_s))
        | (set(rates.env_steps_per_s) - set(known.env_steps_per_s))
    )
    if as_json:
        typer.echo(json.dumps(_cost_json(exp, cost, states, rates, measured)))
    else:
        _print_cost(exp, cost, states, rates, measured)
    if not dry_run:
        _run(exp, root, states, no_tui)


def _duration(hours: float) -> str:
    if hours < 1 / 60:
        return f"{hours * 3600:.0f} s"
    return f"{hours * 60:.1f} min" if hours < 1 else f"{hours:,.2f} h"


def _to_do_hours(cost: GridCost, states: dict[str, CellState]) -> float:
    """The hours the cells not yet done still take, pro rata of the env steps left."""
    hours = 0.0
    for c in cost.cells:
        state = states[c.cell]
        if state.status != "done":
            hours += c.hours * max(0.0, 1.0 - state.env_steps / c.env_steps)
    return hours


def _cost_json(
    exp: Experiment,
    cost: GridCost,
    states: dict[str, CellState],
    rates: Rates,
    measured: list[str],
) -> dict:
    doc = cost.to_json()
    for row in doc["cells"]:
        row["state"] = asdict(states[row["cell"]])
    doc["total"]["hours_to_do"] = _to_do_hours(cost, states)
    return {
        "experiment": exp.name,
        "file": str(exp.source),
        "formula": FORMULAS[exp.runner],
        **doc,
        "rates": asdict(rates),
        "measured_now": measured,
    }


def _state_text(state: CellState) -> str:
    if state.status == "resume":
        return f"resume at {state.env_steps:,}"
    return state.status


def _print_cost(
    exp: Experiment,
    cost: GridCost,
    states: dict[str, CellState],
    rates: Rates,
    measured: list[str],
) -> None:
    console = Console(width=None if sys.stdout.isatty() else 160)  # logs get every column
    table = Table(title=f"experiment {exp.name}: {len(cost.cells)} cells, runner {exp.runner}")
    headers = ["cell", "env steps", "updates", "updates/s", "env steps/s", "learner"]
    headers += ["acting", "eval steps", "eval", "time", "bound", "state"]
    for i, header in enumerate(headers):
        table.add_column(header, justify="left" if i in (0, 10, 11) else "right")
    for c in cost.cells:
        per_s = f"{c.env_steps_per_s:.3g}" + (f" x{c.actors}" if cost.runner == "cluster" else "")
        table.add_row(
            c.cell,
            f"{c.env_steps:,}",
            f"{c.updates:,.0f}",
            f"{c.updates_per_s:.3g}",
            per_s,
            _duration(c.learner_h),
            _duration(c.acting_h),
            f"{c.eval_env_steps:,}",
            _duration(c.eval_h),
            _duration(c.hours),
            c.bound,
            _state_text(states[c.cell]),
        )
    table.add_section()
    table.add_row(
        "total",
        f"{cost.env_steps:,}",
        f"{cost.updates:,.0f}",
        *[""] * 4,
        f"{cost.eval_env_steps:,}",
        "",
        _duration(cost.hours),
        "",
        f"to do: {_duration(_to_do_hours(cost, states))}",
    )
    console.print(table)
    console.print(FORMULAS[exp.runner])
    for kind, table_rates in (("learner", rates.updates_per_s), ("acting", rates.env_steps_per_s)):
        unit = "updates/s" if kind == "learner" else "env steps/s"
        for key, value in sorted(table_rates.items()):
            source = "measured now" if key in measured else "from --rates"
            console.print(f"  {kind} {key}: {value:.3g} {unit} ({source})")


@contextmanager
def _signals(runner: str) -> Iterator[threading.Event]:
    """An event set by SIGINT, SIGTERM or SIGHUP for the cluster (it then stops its
    processes); in process, SIGTERM interrupts like Ctrl-C (the trainer checkpoints as it
    stops). The handlers before are restored on leaving."""
    stop = threading.Event()

    def set_stop(signum: int, frame: object) -> None:
        stop.set()

    def interrupt(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    if runner == "cluster":
        handlers = {sig: set_stop for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}
    else:
        handlers = {signal.SIGTERM: interrupt}
    before = {sig: signal.signal(sig, handler) for sig, handler in handlers.items()}
    try:
        yield stop
    finally:
        for sig, handler in before.items():
            signal.signal(sig, handler)


def _run(exp: Experiment, root: Path, states: dict[str, CellState], no_tui: bool) -> None:
    from services.experiment.grid import ExperimentError
    from services.experiment.progress import GridProgress, PlainProgress, RichProgress
    from services.experiment.runner import Stopped, run_grid

    total = sum(c.env_steps for c in exp.cells)
    progress: GridProgress = (
        PlainProgress(exp.name, len(exp.cells), total)
        if no_tui
        else RichProgress(exp.name, len(exp.cells), total, Console(stderr=True, log_path=False))
    )
    try:
        with _signals(exp.runner) as stop:
            try:
                outcomes = run_grid(exp, root, states, progress, stop)
            finally:
                progress.close()
    except Stopped as exc:
        log.warning("%s; run the same command again to resume", exc)
        raise typer.Exit(130) from None
    except ExperimentError as exc:
        raise _fail(str(exc)) from None
    _print_outcomes(exp, outcomes)


def _print_outcomes(exp: Experiment, outcomes: list[Outcome]) -> None:
    table = Table(title=f"experiment {exp.name}: done")
    for header in ("cell", "status", "env steps", "updates", "eval success", "wall s"):
        table.add_column(header, justify="left" if header in ("cell", "status") else "right")
    for o in outcomes:
        success = o.summary.get("eval/success")
        table.add_row(
            o.cell,
            o.status,
            f"{o.summary.get('env_steps', 0):,}",
            f"{o.summary.get('updates', 0):,}",
            "-" if success is None else f"{success:.1%}",
            f"{o.summary.get('wall_s', 0):,}",
        )
    Console(file=sys.stderr, width=120).print(table)
