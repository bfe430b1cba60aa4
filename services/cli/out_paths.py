"""Output paths of the commands (``--out`` and the like), made ready before any work: a
folder that cannot be made is a one-line error (exit 2), not a traceback at the end."""

from __future__ import annotations

import os
from pathlib import Path

import typer


def _fail(option: str, path: Path, why: str) -> typer.Exit:
    typer.echo(f"error: {option} {path}: {why}", err=True)
    return typer.Exit(2)


def out_folder(path: Path, option: str = "--out") -> Path:
    """``path`` as a folder, made with its parents; exits 2 naming ``option`` if it cannot."""
    if path.exists() and not path.is_dir():
        raise _fail(option, path, "is a file, not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _fail(option, path, f"cannot make the folder: {exc.strerror or exc}") from None
    if not os.access(path, os.W_OK):
        raise _fail(option, path, "the folder is not writable")
    return path


def out_file(path: Path, option: str = "--out") -> Path:
    """``path`` as a file to write, its parent folder made; exits 2 naming ``option`` if the
    folder cannot be made or written, or ``path`` is a folder."""
    if path.is_dir():
        raise _fail(option, path, "is a folder, not a file")
    out_folder(path.parent, option)
    return path
