"""`gspl graph ...`: inspect the goal graph and plan in it."""

from __future__ import annotations

import json
import sys

import typer

from common.goal_graph import NOVEL_OBJECTS, GoalGraph, StructureError, novel_graph
from common.graph_stats import graph_stats
from common.structure_art import draw
from services.cli.choices import NOVEL_HELP, OBJECTS_HELP
from services.planner.search import NoPathError, Planner

graph_app = typer.Typer(help="Inspect the goal graph and plan in it.", no_args_is_help=True)


def _fail(message: str) -> typer.Exit:
    typer.echo(f"error: {message}", err=True)
    return typer.Exit(2)


def graph_for(objects: str | None, novel: bool = False) -> GoalGraph:
    """The paper's graph, extended with ``objects`` (``"t,y"``) or, with ``novel``, with all;
    exits with status 2 naming an unknown object letter."""
    letters = (objects or "").split(",") + (list(NOVEL_OBJECTS) if novel else [])
    try:
        return novel_graph(letters)
    except ValueError as exc:
        raise _fail(str(exc)) from None


def _index(graph: GoalGraph, name: str) -> int:
    try:
        return graph.index(name)
    except StructureError as exc:
        raise _fail(str(exc)) from None


@graph_app.command("stats")
def stats(
    max_height: int = typer.Option(5, "--max-height", "-H", help="Restrict to this height."),
    as_json: bool = typer.Option(False, "--json", help="Print one JSON object."),
    objects: str | None = typer.Option(None, "--objects", help=OBJECTS_HELP),
) -> None:
    """Counts of structures, edges, goals and end goals."""
    graph = graph_for(objects)
    try:
        figures = graph_stats(graph, max_height)
    except ValueError as exc:
        raise _fail(str(exc)) from None
    if as_json:
        typer.echo(json.dumps(figures))
        return
    for key, value in figures.items():
        typer.echo(f"{key:28s} {value}")


@graph_app.command("plan")
def plan(
    start: str = typer.Argument(..., help="Current structure, e.g. ___ or c_c,_b_."),
    goal: str = typer.Argument(..., help="Goal structure, e.g. c_c,_b_,_r_."),
    as_json: bool = typer.Option(False, "--json", help="Print the subgoals as a JSON list."),
    objects: str | None = typer.Option(None, "--objects", help=OBJECTS_HELP),
    novel: bool = typer.Option(False, "--novel", help=NOVEL_HELP),
) -> None:
    """Print the subgoal sequence from START to GOAL, one structure a line."""
    graph = graph_for(objects, novel)
    start_index, goal_index = _index(graph, start), _index(graph, goal)
    try:
        path = Planner(graph).plan(start_index, goal_index)
    except NoPathError as exc:
        raise _fail(str(exc)) from None
    names = [graph.name(i) for i in path]
    typer.echo(json.dumps(names) if as_json else "\n".join(names))


@graph_app.command("show")
def show(
    name: str = typer.Argument(..., help="Structure name, e.g. c_c,_b_,_r_."),
    objects: str | None = typer.Option(None, "--objects", help=OBJECTS_HELP),
    novel: bool = typer.Option(False, "--novel", help=NOVEL_HELP),
) -> None:
    """Draw a structure in the terminal."""
    graph = graph_for(objects, novel)
    index = _index(graph, name)
    kinds = ", ".join(graph.block_kinds(index)) or "none"
    typer.echo(draw(graph, index))
    typer.echo(
        f"index {index}  height {graph.height(index)}  blocks {graph.num_blocks(index)} ({kinds})"
        f"  goal {graph.is_goal(index)}  end goal {graph.is_end_goal(index)}"
    )


@graph_app.command("list")
def list_structures(
    which: str = typer.Option("end-goals", help="all | goals | end-goals"),
    max_height: int = typer.Option(5, "--max-height", "-H", help="Restrict to this height."),
    as_json: bool = typer.Option(False, "--json", help="Print a JSON list of {index, name}."),
    objects: str | None = typer.Option(None, "--objects", help=OBJECTS_HELP),
) -> None:
    """List structures with their stable indices."""
    graph = graph_for(objects)
    if not 1 <= max_height <= graph.max_height:
        raise _fail(f"--max-height must be in 1..{graph.max_height}, got {max_height}")
    choices = {
        "all": [i for i in range(len(graph)) if graph.height(i) <= max_height],
        "goals": graph.goals(max_height),
        "end-goals": graph.end_goals(max_height),
    }
    if which not in choices:
        raise _fail(f"--which must be one of {', '.join(choices)}, got {which!r}")
    rows = [{"index": i, "name": graph.name(i)} for i in choices[which]]
    if as_json:
        json.dump(rows, sys.stdout)
        sys.stdout.write("\n")
        return
    for row in rows:
        typer.echo(f"{row['index']:4d}  {row['name']}")
