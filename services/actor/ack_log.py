"""The actor's audit of acknowledged episodes, kept when ``cluster.ack_log`` is on.

One line per episode replay confirmed (``stored`` or ``duplicate``): the hex digest replay
keys it by, ``common.episode_digest.payload_digest`` of the bytes sent, which are the
episode's canonical ``common.wire.encode``. Lines go to ``runs/<run>/acks/actor-<id>.log``,
flushed one by one, so a SIGKILL loses at most the line being written (an ack never
logged is simply not claimed). ``gspl bench chaos`` checks every logged digest against
replay's segments.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TextIO

from common.config import Config
from common.episode_digest import DIGEST_BYTES, payload_digest
from services.actor.outbox import InsertResult

FOLDER = "acks"

Send = Callable[[bytes], InsertResult]


def ack_log_path(run_path: Path, actor_id: int) -> Path:
    """Where actor ``actor_id`` of the run in ``run_path`` logs its acknowledged episodes."""
    return run_path / FOLDER / f"actor-{actor_id}.log"


class AckLog:
    """An open ack log, appended to."""

    def __init__(self, file: TextIO) -> None:
        self._file = file

    def logged(self, send: Send) -> Send:
        """``send``, logging each payload replay confirms."""

        def send_and_log(payload: bytes) -> InsertResult:
            result = send(payload)
            if result.status == "stored":
                self._file.write(payload_digest(payload).hex() + "\n")
                self._file.flush()
            return result

        return send_and_log


def with_ack_log(acks: AckLog | None, send: Send) -> Send:
    """``send``, logged when there is an ack log."""
    return send if acks is None else acks.logged(send)


@contextmanager
def open_ack_log(cfg: Config, run_path: Path, actor_id: int) -> Iterator[AckLog | None]:
    """The actor's ack log while the block runs, or None when ``cluster.ack_log`` is off."""
    if not cfg.cluster.ack_log:
        yield None
        return
    path = ack_log_path(run_path, actor_id)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("a", encoding="ascii") as file:
        yield AckLog(file)


def read_acks(run_path: Path) -> list[str]:
    """Every digest the run's actors logged (whole lines only), log by log."""
    digests = []
    for path in sorted((run_path / FOLDER).glob("actor-*.log")):
        lines = path.read_text(encoding="ascii", errors="replace").split("\n")
        digests += [line for line in lines[:-1] if len(line) == 2 * DIGEST_BYTES]
    return digests
