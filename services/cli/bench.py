"""`gspl bench ...`: benchmarks that print one JSON document."""

from __future__ import annotations

import typer

bench_app = typer.Typer(help="Benchmarks; each prints one JSON object.", no_args_is_help=True)
