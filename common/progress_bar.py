"""The progress bar every long gspl command shows on stderr (rich), with a free-text
``info`` field for the figures of the moment."""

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


def progress_bar(description: str, quiet: bool = False) -> Progress:
    """A bar named ``description``: done of total, percent, elapsed, eta and ``info``
    (hidden when ``quiet``)."""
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
