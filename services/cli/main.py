"""Entry point of the `gspl` command: one typer app with a sub-app per area; its options
(``--log-level``, ``--version``) come before the command."""

from __future__ import annotations

import os
from importlib.metadata import PackageNotFoundError, version
from typing import Annotated

import typer

from common.logs import LEVEL_ENV, LEVELS, setup_logging
from services.cli.abstraction_cmd import abstraction_app
from services.cli.actor_cmd import actor
from services.cli.bench import bench_app
from services.cli.cluster_cmd import down, scale, secret, up
from services.cli.config_cmd import config_app
from services.cli.experiment_cmd import experiment
from services.cli.graph import graph_app
from services.cli.report_cmd import report
from services.cli.router_cmd import router
from services.cli.services_cmd import learner, planner, replay, serve
from services.cli.sim import sim_app
from services.cli.train import evaluate, train

app = typer.Typer(
    name="gspl",
    help="Graph-structured policy learning for multi-goal block construction.",
    no_args_is_help=True,
    add_completion=False,
)


def _show_version(show: bool) -> None:
    if show:
        try:
            typer.echo(f"gspl {version('gspl')}")
        except PackageNotFoundError:
            typer.echo("error: the gspl package is not installed (pip install -e .)", err=True)
            raise typer.Exit(2) from None
        raise typer.Exit()


@app.callback()
def main(
    ctx: typer.Context,
    log_level: Annotated[
        str | None,
        typer.Option(
            "--log-level",
            envvar=LEVEL_ENV,
            help=f"Log level: {' | '.join(LEVELS)} (default info); processes started by"
            " `gspl up` take it too.",
        ),
    ] = None,
    _version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_show_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """Log as the command's role (its name), at --log-level, before the command runs."""
    try:
        setup_logging(ctx.invoked_subcommand or "gspl", log_level)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    if log_level is not None:
        os.environ[LEVEL_ENV] = log_level  # inherited by the processes `gspl up` starts


app.add_typer(graph_app, name="graph")
app.add_typer(sim_app, name="sim")
app.add_typer(bench_app, name="bench")
app.add_typer(config_app, name="config")
app.add_typer(abstraction_app, name="abstraction")
app.command("train")(train)
app.command("eval")(evaluate)
app.command("actor")(actor)
app.command("replay")(replay)
app.command("learner")(learner)
app.command("planner")(planner)
app.command("serve")(serve)
app.command("up")(up)
app.command("down")(down)
app.command("scale")(scale)
app.command("secret")(secret)
app.command("router")(router)
app.command("experiment")(experiment)
app.command("report")(report)


if __name__ == "__main__":
    app()
