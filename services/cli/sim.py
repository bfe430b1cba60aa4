"""`gspl sim ...`: the PyBullet block domain (scripted oracle, snapshots)."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated

import typer

from common.goal_graph import GoalGraph
from common.goal_sets import parse_goal_set
from services.cli.choices import GOAL_SET_HELP, NOVEL_HELP, OBJECTS_HELP
from services.cli.graph import graph_for
from services.cli.out_paths import out_file

sim_app = typer.Typer(help="The PyBullet block domain.", no_args_is_help=True)


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def _graph_and_goals(spec: str, objects: str | None, novel: bool) -> tuple[GoalGraph, list[int]]:
    graph = graph_for(objects, novel)
    try:
        return graph, parse_goal_set(graph, spec)
    except ValueError as exc:
        raise _fail(str(exc)) from None


@sim_app.command("oracle")
def oracle(
    goals: str = typer.Option("all", "--goals", help=GOAL_SET_HELP),
    trials: int = typer.Option(3, "--trials", min=1, help="Episodes per goal."),
    seed: int = typer.Option(0, "--seed", help="Environment seed."),
    max_steps: int = typer.Option(25, "--max-steps", min=1, help="Step limit per episode."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object only."),
    objects: str | None = typer.Option(None, "--objects", help=OBJECTS_HELP),
    novel: bool = typer.Option(False, "--novel", help=NOVEL_HELP),
) -> None:
    """Build every goal of a set with the scripted oracle; per-goal and overall success."""
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from services.blocks.env import BlockEnv
    from services.blocks.oracle import Oracle

    graph, indices = _graph_and_goals(goals, objects, novel)
    env = BlockEnv(graph, seed=seed)
    bot = Oracle(env)
    per_goal: dict[str, dict[str, float | int]] = {}
    steps = 0
    start = time.perf_counter()
    with Progress(console=Console(stderr=True), disable=as_json, transient=True) as bar:
        task = bar.add_task("oracle", total=len(indices) * trials)
        for goal in indices:
            results = [bot.run(goal, max_steps) for _ in range(trials)]
            steps += sum(r.steps for r in results)
            per_goal[graph.name(goal)] = {
                "success": sum(r.success for r in results) / trials,
                "progress": round(sum(r.progress for r in results) / trials, 4),
                "disagreements": sum(r.disagreements for r in results),
                "left_workspace": sum(r.left_workspace for r in results),
                "steps": sum(r.steps for r in results),
            }
            bar.advance(task, trials)
    elapsed = time.perf_counter() - start
    env.close()
    rates = {name: float(v["success"]) for name, v in per_goal.items()}
    worst = min(rates, key=rates.__getitem__)
    summary = {
        "seed": seed,
        "trials": trials,
        "goals": len(indices),
        "episodes": len(indices) * trials,
        "overall_success": round(sum(rates.values()) / len(rates), 4),
        "min_goal_success": rates[worst],
        "worst_goal": worst,
        "disagreements": sum(int(v["disagreements"]) for v in per_goal.values()),
        "steps": steps,
        "steps_per_s": round(steps / elapsed, 1),
    }
    if as_json:
        typer.echo(json.dumps({**summary, "per_goal": per_goal}))
        return
    table = Table("goal", "success", "progress", "disagreements")
    for name, v in per_goal.items():
        table.add_row(name, f"{v['success']:.2f}", f"{v['progress']:.2f}", str(v["disagreements"]))
    console = Console()
    console.print(table)
    for key, value in summary.items():
        console.print(f"{key:18s} {value}")


@sim_app.command("snapshot")
def snapshot(
    goal: Annotated[str, typer.Argument(help="Structure to build, e.g. c_c,_b_,_r_.")],
    out: Annotated[Path, typer.Option("--out", help="PNG file to write.")],
    seed: int = typer.Option(0, "--seed", help="Environment seed."),
    width: int = typer.Option(480, "--width", min=16, help="Image width in pixels."),
    height: int = typer.Option(360, "--height", min=16, help="Image height in pixels."),
    objects: str | None = typer.Option(None, "--objects", help=OBJECTS_HELP),
    novel: bool = typer.Option(False, "--novel", help=NOVEL_HELP),
) -> None:
    """Build a goal with the oracle and write an RGB picture of the scene."""
    from PIL import Image

    from services.blocks.env import BlockEnv
    from services.blocks.oracle import Oracle

    graph, indices = _graph_and_goals(goal, objects, novel)
    if len(indices) != 1:
        raise _fail(f"snapshot takes one structure, got {len(indices)} in {goal!r}")
    out_file(out)
    index = indices[0]
    with BlockEnv(graph, seed=seed) as env:
        result = Oracle(env).run(index)
        reading = env.reading()
        Image.fromarray(env.render_rgb(width, height)).save(out)
    typer.echo(f"wrote {out}: platform reads {graph.state_label(reading.state)}")
    if not result.success:
        typer.echo(f"error: the oracle did not build {goal}: {reading.reason}", err=True)
        raise typer.Exit(1)
