"""TensorBoard event files of a run (``run.tensorboard``), beside its ``metrics.jsonl``.

The writer needs the optional ``tensorboard`` package (``pip install -e '.[tensorboard]'``),
imported only when a run turns it on.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib.util import find_spec
from pathlib import Path
from typing import Any

INSTALL = "pip install -e '.[tensorboard]'"


def check_tensorboard() -> None:
    """Raise ValueError, saying how to install it, when the tensorboard package is absent."""
    if find_spec("tensorboard") is None:
        raise ValueError(f"run.tensorboard needs the tensorboard package: {INSTALL}")


class ScalarLog:
    """TensorBoard scalars of metrics records: each number of a record under its
    ``metrics.jsonl`` name, at the record's ``env_steps``; a map of numbers (such as
    ``eval/per_goal``) as one scalar per entry, ``<name>/<key>``."""

    def __init__(self, folder: Path) -> None:
        check_tensorboard()
        from torch.utils.tensorboard import SummaryWriter

        self._writer = SummaryWriter(log_dir=str(folder))

    def add(self, record: Mapping[str, Any]) -> None:
        """Write the record's numbers (not ``env_steps``, the step) and flush them."""
        step = int(record["env_steps"])
        for tag, value in scalars(record).items():
            self._writer.add_scalar(tag, value, step)
        self._writer.flush()

    def close(self) -> None:
        """Flush and close the event file."""
        self._writer.close()


def scalars(record: Mapping[str, Any]) -> dict[str, float]:
    """The tags and values a record is written as: its numbers but ``env_steps``, and the
    numbers of its maps one level down."""
    found: dict[str, float] = {}
    for key, value in record.items():
        if key == "env_steps":
            continue
        if _is_number(value):
            found[key] = float(value)
        elif isinstance(value, Mapping):
            found.update({f"{key}/{k}": float(v) for k, v in value.items() if _is_number(v)})
    return found


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)
