"""Writing a file so that readers see the old contents or the new, never a part."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO


def atomic_write(
    path: str | Path, write: Callable[[BinaryIO], object], durable: bool = True
) -> None:
    """Call ``write`` on a temporary file beside ``path`` (its folder made if missing),
    flush it to disk (``durable``; without it readers still never see a part, but a power
    loss may lose the write) and rename it over ``path``; on any error the temporary file
    goes."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            if durable:
                os.fsync(f.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
