"""The run directory ``runs/<name>/``: config, metrics JSONL, checkpoints, evaluations."""

from __future__ import annotations

import json
import os
import time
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
        """The checkpoint a resume starts from."""
        return self.checkpoints / "latest.pt"

    @property
    def finished(self) -> Path:
        """The summary a run writes when it ends (at its target or its env-step budget)."""
        return self.path / "finished.json"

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
