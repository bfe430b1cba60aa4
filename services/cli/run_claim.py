"""Whether `gspl train` and `gspl up` may use a run folder, and how.

A folder that holds a run (a checkpoint or ``finished.json``) is refused unless
``--resume`` (carry the run on) or ``--overwrite`` (move the folder aside to the sibling
``<name>.replaced-<UTC time>`` and start again; nothing is deleted) is given. ``--resume``
on a folder that holds no run starts it fresh, so the same command with ``--resume`` again
carries on what the first one started. A run asked to resume that has already finished
under its budget is left as it is.
"""

from __future__ import annotations

from pathlib import Path

from common.config import Config
from common.run_dir import RunDir

RESUME_HELP = "Carry on the run in runs/<name>/ (start it if the folder holds none)."
OVERWRITE_HELP = "Move runs/<name>/ aside to runs/<name>.replaced-<UTC time> and start again."


class RunFolderError(ValueError):
    """The command may not use the run folder as asked."""


def resumes(run: RunDir, resume: bool, overwrite: bool) -> bool:
    """True when the command carries on the run in ``run``'s folder, False when it starts
    one; raises RunFolderError for both flags, for a run folder without either, and for
    one asked to resume that holds a run but no ``latest.pt``."""
    if resume and overwrite:
        raise RunFolderError("give --resume or --overwrite, not both")
    held = run.held()
    if held is None or overwrite:
        return False
    shown = held.relative_to(run.path)
    if not resume:
        raise RunFolderError(
            f"{run.path} holds a run ({shown}); --resume carries it on, --overwrite moves it "
            "aside and starts again"
        )
    if not run.latest_checkpoint.exists():
        raise RunFolderError(
            f"cannot resume {run.path}: it holds {shown} but no checkpoints/latest.pt; "
            "--overwrite moves it aside and starts again"
        )
    return True


def finished(run: RunDir, cfg: Config) -> str | None:
    """The line that says a run to resume needs no more work under ``cfg``, if so."""
    reason = run.done(cfg.run.env_steps, cfg.run.stop_at_success)
    if reason is None:
        return None
    return f"run {run.name!r} in {run.path} is finished ({reason}); nothing to do"


def clear(run: RunDir, overwrite: bool) -> Path | None:
    """With ``overwrite``, move the run folder aside if there is one; where it went."""
    return run.move_aside() if overwrite and run.path.exists() else None
