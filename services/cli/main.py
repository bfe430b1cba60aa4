"""Entry point of the `gspl` command: one typer app with a sub-app per area."""

from __future__ import annotations

import typer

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
