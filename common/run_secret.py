"""The run's secret, and the signatures that let only the run's learner set the actors' weights.

The secret is 32 random bytes in ``runs/<name>/secret.key`` (mode 0600), made by ``gspl up``
(or ``gspl secret``) before any process starts, with ``O_CREAT | O_EXCL`` so that an existing
file is never overwritten. A file that group or others may access is refused, as is one that
does not hold exactly 32 bytes. ``GSPL_RUN_SECRET_FILE`` names a file to use instead (a Docker
or Kubernetes secret, typically mounted read-only by the orchestrator): it must be a regular
file of at least 32 bytes, used as it is; its mode is the orchestrator's, so it is not checked.

A signed payload is ``SIGNED_MAGIC || mac || body``, where ``body`` is the exact wire
encoding of the message and ``mac`` is HMAC-SHA256 under the secret of
``MAC_LABEL || len(run) (2 bytes, big-endian) || run (UTF-8) || body``: the run name and the
label keep a signature from being replayed into another run or another purpose. ``verify``
checks the signature with ``hmac.compare_digest`` before anything parses the body.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

SECRET_BYTES = 32
SECRET_FILE = "secret.key"
SECRET_ENV = "GSPL_RUN_SECRET_FILE"
"""Environment variable naming a secret file that replaces ``runs/<name>/secret.key``."""
SIGNED_MAGIC = b"GSPLMAC1"
"""Prefix of a signed payload (a wire message starts with a msgpack map byte, never 'G')."""
MAC_LABEL = b"gspl weights v1\x00"
MAC_BYTES = hashlib.sha256().digest_size
SIGNATURE_OVERHEAD = len(SIGNED_MAGIC) + MAC_BYTES
"""Bytes a signature adds to a payload."""
_MAX_SECRET_FILE = 4096


class SecretError(Exception):
    """The run's secret is missing or unusable; the text names the file and what to do."""


class Unauthenticated(ValueError):
    """A payload without a valid signature of this run; the text says what is wrong."""


def secret_path(run_path: Path | str) -> Path:
    """Where the secret of the run in folder ``run_path`` lives."""
    return Path(run_path) / SECRET_FILE


def _read(path: Path, check_mode: bool) -> bytes:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        raise SecretError(f"{path}: no such file") from None
    except OSError as exc:
        raise SecretError(f"{path}: cannot open the run secret: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise SecretError(f"{path}: the run secret must be a regular file")
        if check_mode and info.st_mode & 0o077:
            raise SecretError(
                f"{path}: the run secret is accessible by group or others "
                f"(mode {stat.S_IMODE(info.st_mode):04o}); run `chmod 600 {path}`"
            )
        data = os.read(fd, _MAX_SECRET_FILE + 1)
    finally:
        os.close(fd)
    if check_mode and len(data) != SECRET_BYTES:
        raise SecretError(
            f"{path}: the run secret holds {len(data)} bytes, expected {SECRET_BYTES} "
            "(remove it and start the run again to make a new one)"
        )
    if not SECRET_BYTES <= len(data) <= _MAX_SECRET_FILE:
        raise SecretError(
            f"{path}: the run secret holds {len(data)} bytes, expected {SECRET_BYTES} "
            f"to {_MAX_SECRET_FILE}"
        )
    return data


def create_secret(run_path: Path | str) -> Path:
    """Make ``run_path/secret.key`` with 32 random bytes, mode 0600, unless it exists; check
    an existing one as ``load_secret`` does. The file's path; raises SecretError."""
    path = secret_path(run_path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    except FileExistsError:
        _read(path, check_mode=True)
        return path
    except OSError as exc:
        raise SecretError(f"{path}: cannot create the run secret: {exc.strerror or exc}") from None
    try:
        data = secrets.token_bytes(SECRET_BYTES)
        while data:
            data = data[os.write(fd, data) :]
        os.fsync(fd)
    finally:
        os.close(fd)
    return path


def load_secret(run_path: Path | str, environ: Mapping[str, str] | None = None) -> bytes:
    """The secret of the run in folder ``run_path``: from the file ``GSPL_RUN_SECRET_FILE``
    names when set, else ``run_path/secret.key``; raises SecretError naming the file."""
    env = os.environ if environ is None else environ
    override = env.get(SECRET_ENV, "")
    if override:
        try:
            return _read(Path(override), check_mode=False)
        except SecretError as exc:
            raise SecretError(f"{exc} ({SECRET_ENV})") from None
    path = secret_path(run_path)
    try:
        return _read(path, check_mode=True)
    except SecretError as exc:
        if path.exists() or path.is_symlink():
            raise
        raise SecretError(
            f"{path}: the run has no secret; `gspl up` makes one, as does "
            f"`gspl secret --run {Path(run_path).name} --root {Path(run_path).parent}`, "
            f"or set {SECRET_ENV} to a secret file"
        ) from exc


def ensure_secret(run_path: Path | str, environ: Mapping[str, str] | None = None) -> bytes:
    """What a launcher calls before starting the run's processes: the secret they will load
    (the ``GSPL_RUN_SECRET_FILE`` one when set, else ``run_path/secret.key``, made if absent)."""
    env = os.environ if environ is None else environ
    if not env.get(SECRET_ENV, ""):
        create_secret(run_path)
    return load_secret(run_path, env)


@dataclass(frozen=True)
class RunKey:
    """The run's name and secret: signs payloads and checks their signatures."""

    run: str
    secret: bytes = field(repr=False)

    def __post_init__(self) -> None:
        if len(self.secret) < SECRET_BYTES:
            raise ValueError(f"a run secret needs at least {SECRET_BYTES} bytes")
        if len(self.run.encode()) > 0xFFFF:
            raise ValueError("run name too long")

    @classmethod
    def load(cls, run: str, root: Path | str, environ: Mapping[str, str] | None = None) -> RunKey:
        """The key of run ``run`` under the runs folder ``root``; raises SecretError."""
        return cls(run, load_secret(Path(root) / run, environ))

    def mac(self, body: bytes | bytearray | memoryview) -> bytes:
        """HMAC-SHA256 of the label, the run name and ``body``."""
        name = self.run.encode()
        h = hmac.new(self.secret, MAC_LABEL, hashlib.sha256)
        h.update(len(name).to_bytes(2, "big"))
        h.update(name)
        h.update(body)
        return h.digest()

    def sign(self, body: bytes) -> bytes:
        """``body`` (an encoded message) with its signature in front."""
        return SIGNED_MAGIC + self.mac(body) + body

    def verify(self, payload: bytes | bytearray | memoryview) -> memoryview:
        """The body of a payload signed with this key (a view, not a copy); raises
        Unauthenticated for an unsigned payload or a signature that does not match."""
        view = memoryview(payload).cast("B")
        head = len(SIGNED_MAGIC)
        if len(view) < SIGNATURE_OVERHEAD or view[:head] != SIGNED_MAGIC:
            raise Unauthenticated("payload is not signed")
        mac, body = bytes(view[head:SIGNATURE_OVERHEAD]), view[SIGNATURE_OVERHEAD:]
        if not hmac.compare_digest(mac, self.mac(body)):
            raise Unauthenticated(f"signature does not match the key of run {self.run!r}")
        return body
