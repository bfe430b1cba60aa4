"""The run directory ``runs/<name>/``: config, metrics JSONL, checkpoints, evaluations."""

from __future__ import annotations

import json
import os
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any


class RunDir:
    """Paths and writers of one run; its folders are made unless ``create`` is False (a
    run only read)."""

    def __init__(self, name: str, root: Path | str = "runs", create: bool = True) -> None:
        self.check_name(name)
        self.name = name
        self.path = Path(root) / name
        if create:
            self.path.mkdir(parents=True, exist_ok=True)
            self.checkpoints.mkdir(exist_ok=True)

    @staticmethod
    def check_name(name: str) -> None:
        """Raise ValueError unless ``name`` is a plain folder name."""
        if not name or "/" in name or name.startswith("."):
            raise ValueError(f"run name must be a plain folder name, got {name!r}")

    @property
    def config(self) -> Path:
        """The resolved config the run was started with."""
        return self.path / "config.toml"

    @property
    def metrics(self) -> Path:
        """One JSON object a line, appended as the run goes."""
        return self.path / "metrics.jsonl"

    @property
    def checkpoints(self) -> Path:
        """Folder of ``.pt`` checkpoints."""
        return self.path / "checkpoints"

    @property
    def latest_checkpoint(self) -> Path:
        """The checkpoint a resume starts from: the newest ``ckpt-<updates>.pt``'s contents."""
        return self.checkpoints / "latest.pt"

    @property
    def best_checkpoint(self) -> Path:
        """The network of the best greedy evaluation so far (``gspl eval --which best``)."""
        return self.checkpoints / "best.pt"

    def checkpoint_at(self, updates: int) -> Path:
        """The rotated checkpoint written at ``updates`` learner updates."""
        return self.checkpoints / f"ckpt-{updates}.pt"

    def rotated_checkpoints(self) -> list[Path]:
        """The ``ckpt-<updates>.pt`` files, oldest first."""
        found = []
        for path in self.checkpoints.glob("ckpt-*.pt"):
            updates = path.stem.removeprefix("ckpt-")
            if updates.isdigit():
                found.append((int(updates), path))
        return [path for _, path in sorted(found)]

    @property
    def finished(self) -> Path:
        """The summary a run writes when it ends (at its target or its env-step budget)."""
        return self.path / "finished.json"

    def held(self) -> Path | None:
        """What shows the folder holds a run (a checkpoint or ``finished.json``), if any."""
        for path in (self.latest_checkpoint, self.finished, *self.rotated_checkpoints()):
            if path.exists():
                return path
        return None

    def done(self, env_steps: int, stop_at_success: float) -> str | None:
        """Why the run needs no more work under this budget (``env_steps`` and
        ``stop_at_success``), from its ``finished.json``: its budget is spent, or it stopped
        at a target at least as high; None when it has work left (or never finished)."""
        try:
            summary = json.loads(self.finished.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if not isinstance(summary, dict):
            return None
        steps = summary.get("env_steps", 0)
        reached = summary.get("stop_at_success")
        if (
            summary.get("stop_reason") == "target"
            and stop_at_success > 0
            and isinstance(reached, int | float)
            and reached >= stop_at_success
        ):
            return f"it stopped at eval/success >= {reached} after {steps:,} env steps"
        if isinstance(steps, int) and steps >= env_steps:
            return f"it made {steps:,} of its {env_steps:,} env steps"
        return None

    def move_aside(self) -> Path:
        """Rename the run folder to a sibling ``<name>.replaced-<UTC time>``; its path."""
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%S.%fZ")
        aside = self.path.with_name(f"{self.name}.replaced-{stamp}")
        self.path.rename(aside)
        return aside

    @property
    def replay(self) -> Path:
        """Folder of append-only replay segments."""
        return self.path / "replay"

    def log(self, record: dict[str, Any]) -> None:
        """Append one metrics record (a wall-clock ``time`` is added)."""
        line = json.dumps({"time": round(time.time(), 3), **record}, sort_keys=True)
        with self.metrics.open("a") as fh:
            fh.write(line + "\n")
            fh.flush()
            os.fsync(fh.fileno())

    def read_metrics(self) -> list[dict[str, Any]]:
        """All metrics records written so far."""
        if not self.metrics.exists():
            return []
        with self.metrics.open() as fh:
            return [json.loads(line) for line in fh if line.strip()]
