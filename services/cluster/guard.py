"""Run a command that gets SIGTERM when the process that started it dies (Linux).

``python -m services.cluster.guard PARENT_PID COMMAND [ARG...]`` asks the kernel
(``prctl(PR_SET_PDEATHSIG, SIGTERM)``) to signal it when its parent exits, checks that
its parent is still ``PARENT_PID`` (it may have died already), then replaces itself with
the command, which keeps the setting. The supervisor starts every child through it, so a
supervisor killed with SIGKILL still has its children stop cleanly. Elsewhere than
Linux it only runs the command.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1
USAGE = "usage: python -m services.cluster.guard PARENT_PID COMMAND [ARG...]"


def main(argv: list[str]) -> None:
    """Arm the parent-death signal, then exec ``argv[1:]``."""
    if len(argv) < 2 or not argv[0].isdigit():
        raise SystemExit(USAGE)
    parent = int(argv[0])
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_PDEATHSIG) failed")
        if os.getppid() != parent:
            raise SystemExit(f"guard: parent {parent} has already exited; not starting")
    os.execv(argv[1], argv[1:])


if __name__ == "__main__":
    main(sys.argv[1:])
