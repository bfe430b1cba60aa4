"""The run's key pairs: the learner's signs weights, replay's signs its replies.

Each of the roles in ``KEY_ROLES`` has an Ed25519 key pair in the run folder:
``runs/<name>/<role>.key`` (PEM PKCS8, mode 0600) and ``runs/<name>/<role>.pub`` (PEM
public key), made by ``gspl up`` (or ``gspl secret``) before any process starts, the
private key with ``O_CREAT | O_EXCL`` so that an existing one is never overwritten. A
private key that group or others may access is refused. Only the role itself loads its
private key; every other process loads public keys only, so no actor host can sign
weights or replay replies. ``GSPL_<ROLE>_KEY_FILE`` and ``GSPL_<ROLE>_PUB_FILE`` name files
to use instead (Docker or Kubernetes secrets, mounted by the orchestrator, whose mode is
not checked). Every file is at most 4 KiB, read without following a symbolic link.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path

from common.signing import Signer, Verifier

KEY_ROLES = ("learner", "replay")
"""The roles that sign: the learner its weights, replay its replies."""
_MAX_KEY_FILE = 4096


class SecretError(Exception):
    """A key file is missing or unusable; the text names the file and what to do."""


def key_path(run_path: Path | str, role: str) -> Path:
    """Where the private key of ``role`` of the run in folder ``run_path`` lives."""
    return Path(run_path) / f"{role}.key"


def public_path(run_path: Path | str, role: str) -> Path:
    """Where the public key of ``role`` of the run in folder ``run_path`` lives."""
    return Path(run_path) / f"{role}.pub"


def key_env(role: str, private: bool) -> str:
    """The environment variable naming the file of a role's private or public key."""
    return f"GSPL_{role.upper()}_{'KEY' if private else 'PUB'}_FILE"


def _read(path: Path, check_mode: bool) -> bytes:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        raise SecretError(f"{path}: no such file") from None
    except OSError as exc:
        raise SecretError(f"{path}: cannot open the key: {exc.strerror or exc}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise SecretError(f"{path}: a key must be a regular file")
        if check_mode and info.st_mode & 0o077:
            raise SecretError(
                f"{path}: the private key is accessible by group or others "
                f"(mode {stat.S_IMODE(info.st_mode):04o}); run `chmod 600 {path}`"
            )
        data = os.read(fd, _MAX_KEY_FILE + 1)
    finally:
        os.close(fd)
    if len(data) > _MAX_KEY_FILE:
        raise SecretError(f"{path}: a key file holds at most {_MAX_KEY_FILE} bytes")
    return data


def _write(path: Path, data: bytes, mode: int) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, mode)
    try:
        while data:
            data = data[os.write(fd, data) :]
        os.fsync(fd)
    finally:
        os.close(fd)


def _file(run_path: Path, role: str, private: bool, env: Mapping[str, str]) -> tuple[Path, bool]:
    """The file of a key and whether its mode is checked (not for a named one)."""
    if named := env.get(key_env(role, private), ""):
        return Path(named), False
    return (key_path if private else public_path)(run_path, role), private


def _load_pem(
    run_path: Path | str, role: str, private: bool, environ: Mapping[str, str] | None
) -> tuple[Path, bytes]:
    """The path and PEM bytes of ``role``'s private or public key file."""
    env = os.environ if environ is None else environ
    path, check = _file(Path(run_path), role, private, env)
    try:
        return path, _read(path, check)
    except SecretError as exc:
        raise SecretError(f"{exc} ({_advice(run_path, role, private)})") from None


def load_signer(
    run: str, run_path: Path | str, role: str, environ: Mapping[str, str] | None = None
) -> Signer:
    """The private key of ``role``; raises SecretError naming the file."""
    path, pem = _load_pem(run_path, role, True, environ)
    try:
        return Signer.from_pem(run, pem)
    except ValueError as exc:
        raise SecretError(f"{path}: not an Ed25519 private key in PEM: {exc}") from None


def load_verifier(
    run: str, run_path: Path | str, role: str, environ: Mapping[str, str] | None = None
) -> Verifier:
    """The public key of ``role``; raises SecretError naming the file."""
    path, pem = _load_pem(run_path, role, False, environ)
    try:
        return Verifier.from_pem(run, pem)
    except ValueError as exc:
        raise SecretError(f"{path}: not an Ed25519 public key in PEM: {exc}") from None


def _advice(run_path: Path | str, role: str, private: bool) -> str:
    run = Path(run_path)
    return (
        f"`gspl up` makes the run's keys, as does `gspl secret --run {run.name} --root "
        f"{run.parent}`, or set {key_env(role, private)} to a key file"
    )


def create_secret(run_path: Path | str) -> list[Path]:
    """Make every role's key pair in ``run_path`` unless it exists (a missing public key is
    written from its private key); check an existing private key's mode and that the pair
    matches. The files' paths; raises SecretError."""
    run_path = Path(run_path)
    run_path.mkdir(parents=True, exist_ok=True)
    made: list[Path] = []
    for role in KEY_ROLES:
        path, pub = key_path(run_path, role), public_path(run_path, role)
        try:
            signer = Signer.generate(run_path.name)
            _write(path, signer.to_pem(), 0o600)
        except FileExistsError:
            signer = load_signer(run_path.name, run_path, role, environ={})
        except OSError as exc:
            raise SecretError(f"{path}: cannot create the key: {exc.strerror or exc}") from None
        try:
            _write(pub, signer.verifier.to_pem(), 0o644)
        except FileExistsError:
            known = load_verifier(run_path.name, run_path, role, {}).to_pem()
            if known != signer.verifier.to_pem():
                raise SecretError(f"{pub}: not the public key of {path}") from None
        except OSError as exc:
            raise SecretError(f"{pub}: cannot create the key: {exc.strerror or exc}") from None
        made += [path, pub]
    return made


def ensure_secret(run_path: Path | str, environ: Mapping[str, str] | None = None) -> None:
    """What a launcher calls before starting the run's processes: make the key pairs in
    ``run_path`` unless an environment variable names a key file, then check that every key
    loads."""
    env = os.environ if environ is None else environ
    if not any(env.get(key_env(role, p), "") for role in KEY_ROLES for p in (True, False)):
        create_secret(run_path)
    RunKeys.load(Path(run_path).name, Path(run_path).parent, KEY_ROLES, env)


@dataclass(frozen=True)
class RunKeys:
    """The keys one process of a run holds: every role's public key, and the private keys
    of its own roles only."""

    run: str
    learner_public: Verifier
    replay_public: Verifier
    learner: Signer | None = None
    replay: Signer | None = None

    @classmethod
    def generate(cls, run: str) -> RunKeys:
        """New keys for both roles, held in memory (one process plays every role)."""
        learner, replay = Signer.generate(run), Signer.generate(run)
        return cls(run, learner.verifier, replay.verifier, learner, replay)

    @classmethod
    def load(
        cls,
        run: str,
        root: Path | str,
        private: Collection[str] = (),
        environ: Mapping[str, str] | None = None,
    ) -> RunKeys:
        """The keys of run ``run`` under the runs folder ``root``: the private keys of the
        roles in ``private``, the public keys of the others; raises SecretError."""
        run_path = Path(root) / run
        signers = {r: load_signer(run, run_path, r, environ) for r in KEY_ROLES if r in private}
        publics = {
            r: signers[r].verifier if r in signers else load_verifier(run, run_path, r, environ)
            for r in KEY_ROLES
        }
        return cls(run, publics["learner"], publics["replay"], **signers)

    def signer(self, role: str) -> Signer:
        """The private key of ``role``; raises ValueError when this process lacks it."""
        signer = self.learner if role == "learner" else self.replay if role == "replay" else None
        if signer is None:
            raise ValueError(f"the {role} role needs the run's {role} private key")
        return signer
