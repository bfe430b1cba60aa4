"""`gspl sim ...`: the PyBullet block domain (scripted oracle, snapshots)."""

from __future__ import annotations

import typer

sim_app = typer.Typer(help="The PyBullet block domain.", no_args_is_help=True)
