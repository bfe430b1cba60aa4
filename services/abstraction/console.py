"""What the `gspl abstraction` commands show: progress bars on stderr, and the error a
command refuses its options or inputs with."""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

STDERR = Console(stderr=True)


class CommandError(Exception):
    """A command's options or inputs refused, with the message to show."""


def bar(description: str, quiet: bool = False) -> Progress:
    """A progress bar on stderr with a free-text ``info`` field (hidden when ``quiet``)."""
    return Progress(
        TextColumn(f"[bold]{description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TaskProgressColumn(),
        TimeElapsedColumn(),
        TextColumn("eta"),
        TimeRemainingColumn(),
        TextColumn("{task.fields[info]}"),
        console=STDERR,
        disable=quiet,
    )
