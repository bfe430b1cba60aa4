"""`gspl graph ...`: inspect the goal graph and plan in it."""

from __future__ import annotations

import typer

graph_app = typer.Typer(help="Inspect the goal graph and plan in it.", no_args_is_help=True)
