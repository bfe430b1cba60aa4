"""Progress of a grid: one bar for the grid (cells and env steps), one for the current run;
or plain lines for logs (``--no-tui``).

A run's progress is its metrics records (``runs/<name>/metrics.jsonl``, one every
``LOG_EVERY_STEPS`` env steps): the in-process runner hands them over as they are written,
the cluster runner reads the new lines of the file (``MetricsTail``).
"""

from __future__ import annotations

import json
import sys
import time
from abc import ABC, abstractmethod
from pathlib import Path
from typing import Any, TextIO

from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn, TimeRemainingColumn

PLAIN_EVERY_S = 30.0
"""Least seconds between two plain progress lines of one run."""


class MetricsTail:
    """The latest training record of a metrics file, reading only what was appended."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.latest: dict[str, Any] | None = None

    def read(self) -> dict[str, Any] | None:
        """The latest record with ``env_steps`` and no ``event`` so far (None: none yet)."""
        try:
            with self.path.open("rb") as fh:
                fh.seek(self.offset)
                data = fh.read()
        except FileNotFoundError:
            return self.latest
        *lines, partial = data.split(b"\n")
        self.offset += len(data) - len(partial)
        for line in lines:
            try:
                record = json.loads(line)
            except ValueError:
                continue
            if isinstance(record, dict) and "env_steps" in record and "event" not in record:
                self.latest = record
        return self.latest


def record_info(record: dict[str, Any]) -> str:
    """A metrics record (or a run's summary) in a few figures."""
    if "eval/success" in record:
        return f"evaluated: success {record['eval/success']:.0%}"
    parts = []
    for key, label, pattern in (
        ("charts/success_rate", "success", "{:.0%}"),
        ("losses/td_loss", "loss", "{:.4f}"),
        ("charts/epsilon", "eps", "{:.2f}"),
        ("charts/SPS", "steps/s", "{:.1f}"),
        ("updates", "updates", "{}"),
    ):
        value = record.get(key)
        parts.append(f"{label} {'-' if value is None else pattern.format(value)}")
    return "  ".join(parts)


class GridProgress(ABC):
    """Progress of a grid of ``cells`` cells and ``env_steps`` env steps in all."""

    def __init__(self, name: str, cells: int, env_steps: int) -> None:
        self.name, self.cells, self.env_steps = name, cells, env_steps
        self.cells_done = 0
        self.steps_done = 0  # env steps of the cells before the current one
        self.cell = ""
        self.cell_steps = 0  # the current cell's env steps now

    def skip(self, cell: str, env_steps: int) -> None:
        """A cell that finished earlier."""
        self.cells_done += 1
        self.steps_done += env_steps
        self.log(f"{cell}: finished earlier, skipped")

    def start(self, cell: str, budget: int, done: int) -> None:
        """The cell now run, ``done`` of its ``budget`` env steps made earlier."""
        self.cell, self.cell_steps = cell, done
        self.log(f"{cell}: resuming at {done:,} env steps" if done else f"{cell}: starting")

    def update(self, record: dict[str, Any]) -> None:
        """A metrics record of the current cell."""
        self.cell_steps = int(record["env_steps"])

    def finish(self, budget: int, summary: dict[str, Any]) -> None:
        """The current cell finished with ``summary``."""
        self.cells_done += 1
        self.steps_done += budget
        self.cell_steps = 0
        self.log(f"{self.cell}: finished, {record_info(summary)}")

    @abstractmethod
    def log(self, line: str) -> None:
        """A line for the reader."""

    @abstractmethod
    def close(self) -> None:
        """Stop drawing."""


class PlainProgress(GridProgress):
    """Timestamped lines on a stream, a run's progress at most every ``every_s`` seconds."""

    def __init__(
        self,
        name: str,
        cells: int,
        env_steps: int,
        stream: TextIO | None = None,
        every_s: float = PLAIN_EVERY_S,
    ) -> None:
        super().__init__(name, cells, env_steps)
        self.stream = stream if stream is not None else sys.stderr  # stderr now, not at import
        self.every_s = every_s
        self.budget = 0
        self._last = float("-inf")

    def start(self, cell: str, budget: int, done: int) -> None:
        self.budget = budget
        self._last = float("-inf")
        super().start(cell, budget, done)

    def update(self, record: dict[str, Any]) -> None:
        super().update(record)
        now = time.monotonic()
        if now - self._last >= self.every_s:
            self._last = now
            self.log(
                f"{self.cell}: {self.cell_steps:,}/{self.budget:,} env steps  {record_info(record)}"
            )

    def log(self, line: str) -> None:
        stamp = time.strftime("%H:%M:%S")
        grid = (
            f"cells {self.cells_done}/{self.cells}, "
            f"env steps {self.steps_done + self.cell_steps:,}/{self.env_steps:,}"
        )
        print(f"{stamp} gspl experiment {self.name} [{grid}] {line}", file=self.stream, flush=True)

    def close(self) -> None:
        self.stream.flush()


class RichProgress(GridProgress):
    """Two live bars on the console: the grid and the current run."""

    def __init__(self, name: str, cells: int, env_steps: int, console: Console) -> None:
        super().__init__(name, cells, env_steps)
        self.console = console
        self.bars = Progress(
            TextColumn("[bold]{task.description}"),
            BarColumn(),
            TextColumn("{task.completed:,.0f}/{task.total:,.0f} env steps"),
            TimeElapsedColumn(),
            TimeRemainingColumn(),
            TextColumn("{task.fields[info]}"),
            console=console,
        )
        self.bars.start()
        self.grid = self.bars.add_task(f"grid {name}", total=env_steps, info=self._cells())
        self.run = self.bars.add_task("run", total=1, info="", visible=False)

    def _cells(self) -> str:
        return f"cells {self.cells_done}/{self.cells}"

    def _grid(self) -> None:
        self.bars.update(self.grid, completed=self.steps_done + self.cell_steps, info=self._cells())

    def skip(self, cell: str, env_steps: int) -> None:
        super().skip(cell, env_steps)
        self._grid()

    def start(self, cell: str, budget: int, done: int) -> None:
        super().start(cell, budget, done)
        self.bars.reset(
            self.run, total=budget, completed=done, visible=True, description=cell, info=""
        )
        self._grid()

    def update(self, record: dict[str, Any]) -> None:
        super().update(record)
        self.bars.update(self.run, completed=self.cell_steps, info=record_info(record))
        self._grid()

    def finish(self, budget: int, summary: dict[str, Any]) -> None:
        super().finish(budget, summary)
        self.bars.update(self.run, completed=budget, info=record_info(summary))
        self._grid()

    def log(self, line: str) -> None:
        self.console.log(line)

    def close(self) -> None:
        self.bars.stop()
