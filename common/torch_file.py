"""Reading a torch-saved file of tensors and plain values, without unpickling code."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch


def load_plain(path: str | Path, what: str) -> Any:
    """The contents of ``path`` loaded weights-only on the CPU; FileNotFoundError for a
    missing file, ValueError naming the file and ``what`` it should be for any other."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no {what} at {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a file that is not its own
        raise ValueError(f"{path}: not a {what} (cannot be read: {type(exc).__name__})") from None
