"""The router a supervisor runs for its own cluster, and the credentials it admits.

With a ``LocalRouter`` in the launch spec, the supervisor starts ``gspl router`` before
any other process, with ``--users`` (so the router's access control applies), and every
other process is its client (``cluster.zenoh_router``), logging in as its role with the
file ``GSPL_ZENOH_CREDENTIALS_FILE`` names. The credentials are made once per run folder:
``users.txt`` for the router and ``<role>.cred`` for each role, random 24-byte passwords,
mode 0600 in a folder of mode 0700, each written atomically; a folder that holds all of
them keeps them.
"""

from __future__ import annotations

import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from common.atomic_file import atomic_write
from common.config import ClusterConfig

CLIENT_ROLES = ("replay", "learner", "actor")
"""The roles a supervised cluster runs besides the router, one user each."""
USERS_FILE = "users.txt"


@dataclass(frozen=True)
class LocalRouter:
    """A router on ``listen`` whose credentials live in ``folder``."""

    listen: str
    folder: Path
    max_message_bytes: int = ClusterConfig.max_message_bytes

    @property
    def users_file(self) -> Path:
        """The router's ``user:password`` lines, one per role."""
        return self.folder / USERS_FILE

    def credentials(self, role: str) -> Path:
        """The ``user:password`` line ``role`` logs in with."""
        if role not in CLIENT_ROLES:
            raise ValueError(f"no router credentials for role {role!r}")
        return self.folder / f"{role}.cred"

    def ensure_credentials(self) -> None:
        """Make the users file and every role's credentials unless all of them exist."""
        files = [self.users_file, *(self.credentials(r) for r in CLIENT_ROLES)]
        self.folder.mkdir(parents=True, exist_ok=True)
        os.chmod(self.folder, 0o700)
        if all(f.is_file() for f in files):
            return
        lines = {role: f"{role}:{secrets.token_hex(24)}\n" for role in CLIENT_ROLES}
        for role, line in lines.items():
            _write_private(self.credentials(role), line)
        _write_private(self.users_file, "".join(lines.values()))


def _write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically; the temporary file is made mode 0600."""
    atomic_write(path, lambda f: f.write(text.encode()))
