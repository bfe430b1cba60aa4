"""The gspl command line (typer)."""
