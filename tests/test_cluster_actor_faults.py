"""Actor faults in a cluster started by ``gspl up``: kill -9 of an actor while training, and
hostile payloads on the weights key (junk, unsigned or forged NaN weights, NaN weights and an
old version signed with the run's key), which the actor rejects by reason and never acts
with. Then ``gspl scale`` retires the actor and ``gspl down`` stops the rest."""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import TypeVar

import cluster_testing as ct
import numpy as np
import pytest
import zenoh

from common.bus import Keys, open_session
from common.config import ClusterConfig
from common.run_secret import RunKeys
from common.signed_weights import BROADCAST, Stamp, open_weights, seal_weights
from common.signing import Signer, Verifier, digest
from common.wire import StatsMessage, WeightsMessage, decode, encode
from services.cluster.cluster_file import ClusterState, ProcessRecord, read_cluster

pytestmark = [pytest.mark.timeout(170), pytest.mark.slow]
RUN = "faults"
T = TypeVar("T")
STARTUP_S = 60.0
PROGRESS_S = 60.0


def _one(state: ClusterState, role: str) -> ProcessRecord:
    (record,) = [p for p in state.processes if p.role == role]
    return record


class Cluster:
    """The cluster of one test: its runs folder, Zenoh endpoint and ``gspl up`` process."""

    def __init__(self, tmp_path: Path, supervisor: ct.Proc, zenoh: str) -> None:
        self.tmp, self.root, self.supervisor, self.zenoh = (
            tmp_path,
            tmp_path / "runs",
            supervisor,
            zenoh,
        )

    def ready(self, role: str) -> ProcessRecord | None:
        """The process of ``role`` once it runs and has announced its metrics URL."""
        try:
            record = _one(read_cluster(self.root / RUN), role)
        except (FileNotFoundError, ValueError):
            return None
        return record if record.metrics_url and record.state == "running" else None

    def logs(self) -> str:
        """The tails of the supervisor's and every child's log."""
        parts = [f"--- up\n{self.supervisor.text()[-1500:]}"]
        for log in sorted((self.root / RUN / "logs").glob("*.log")):
            parts.append(f"--- {log.name}\n{log.read_text(errors='replace')[-1500:]}")
        return "\n".join(parts)

    def wait(self, what: str, probe: Callable[[], T | None], timeout: float = PROGRESS_S) -> T:
        """``cluster_testing.wait_for`` with this cluster's logs on failure."""
        return ct.wait_for(what, probe, timeout, self.logs)


def _at_least(url: str, name: str, floor: float) -> float | None:
    value = ct.metric(url, name)
    return value if value is not None and value >= floor else None


def test_killed_actor_rejoins_and_hostile_weights_are_rejected(tmp_path: Path) -> None:
    zenoh = f"tcp/127.0.0.1:{ct.free_port()}"
    up = [
        *("up", "--run", RUN, "--actors", "1", "--preset", "smoke", "--no-tui"),
        *("--root", str(tmp_path / "runs"), "--set", f"cluster.zenoh_listen={zenoh}"),
        *("--set", f"cluster.metrics_port={ct.free_port()}"),
        *("--set", "learner.publish_every_updates=2"),
    ]
    with ct.processes(tmp_path) as start:
        try:
            cluster = Cluster(tmp_path, start("up", ct.gspl(*up)), zenoh)
            _kill_actor(cluster)
            _hostile_weights(cluster)
            _scale_to_zero(cluster)
            _down(cluster)
        finally:
            ct.kill_cluster(tmp_path / "runs" / RUN)


def _kill_actor(c: Cluster) -> None:
    learner = c.wait("learner ready", lambda: c.ready("learner"), STARTUP_S)
    actor = c.wait("actor ready", lambda: c.ready("actor"), STARTUP_S)
    url = learner.metrics_url
    version = c.wait("weights version 1", lambda: _at_least(url, "gspl_learner_weights_version", 1))
    updates = c.wait("learner updates", lambda: _at_least(url, "gspl_learner_updates_total", 1))
    os.kill(actor.pid, signal.SIGKILL)

    def restarted() -> ProcessRecord | None:
        record = c.ready("actor")
        return record if record and record.restarts == 1 and record.pid != actor.pid else None

    actor2 = c.wait("actor restarted", restarted, STARTUP_S)
    log = c.tmp / actor2.log
    versions = c.wait(
        "restarted actor acting", lambda: ct.acting_version(log.read_text())[1:] or None
    )
    assert versions[0] >= version, log.read_text()
    c.wait(
        "learner still updating", lambda: _at_least(url, "gspl_learner_updates_total", updates + 1)
    )
    c.wait(
        "restarted actor stepping",
        lambda: _at_least(actor2.metrics_url, "gspl_actor_env_steps_total", 1),
    )


FORGED_VERSION = 1_000_027


def _latest_weights(
    session: zenoh.Session, keys: Keys, key: Verifier
) -> tuple[Stamp, WeightsMessage] | None:
    for reply in session.get(keys.weights_latest, attachment=os.urandom(16), timeout=5.0):
        if reply.ok is not None:
            stamp, body = open_weights(key, reply.ok.payload.to_bytes())
            return stamp, decode(body, expect=WeightsMessage)
    return None


def _hostile_weights(c: Cluster) -> None:
    actor = c.ready("actor")
    assert actor is not None
    url = actor.metrics_url
    steps = ct.metric(url, "gspl_actor_env_steps_total")
    assert steps is not None
    keys = Keys(RUN)
    key = RunKeys.load(RUN, c.root, ["learner"], environ={})  # made by `gspl up`
    learner = key.signer("learner")  # a compromised learner host: signs what it likes
    session = open_session(ClusterConfig(zenoh_listen=c.zenoh), {"test"})

    def sealed(body: bytes, version: int, signer: Signer = learner, **stamp: bytes) -> bytes:
        fields = {"incarnation": current.incarnation, "nonce": BROADCAST, **stamp}
        return seal_weights(signer, Stamp(version=version, **fields), digest(body), body)

    try:
        current, genuine = c.wait(
            "the latest weights", lambda: _latest_weights(session, keys, key.learner_public)
        )
        poisoned = {name: np.full_like(arr, np.nan) for name, arr in genuine.tensors.items()}
        forged = encode(WeightsMessage(FORGED_VERSION, 0, poisoned))
        expected = {  # payload -> the reason it is rejected for
            b"\x93not weights": "unauthenticated",  # junk
            encode(StatsMessage(0, 0, 0, 0, 0.0, 0.0, {}, {})): "unauthenticated",  # unsigned
            forged: "unauthenticated",  # unsigned NaN weights
            sealed(forged, FORGED_VERSION, Signer.generate(RUN)): "unauthenticated",  # another key
            b"GSPLMAC1" + bytes(32) + forged: "unauthenticated",  # the HMAC format of old
            sealed(forged, FORGED_VERSION): "non_finite",
            sealed(encode(WeightsMessage(0, 0, genuine.tensors)), 0): "stale_version",
            sealed(b"\x93not weights", FORGED_VERSION): "malformed",
            sealed(forged, FORGED_VERSION, nonce=b"n" * 16): "unknown_nonce",  # a replayed reply
        }
        wanted = {reason: list(expected.values()).count(reason) for reason in expected.values()}

        def counted() -> bool:
            for payload in expected:
                session.put(keys.weights, payload)
            return all(
                _at_least(url, f'gspl_actor_weights_rejected_total{{reason="{reason}"}}', n)
                for reason, n in wanted.items()
            )

        c.wait("hostile weights rejected by reason", counted, 30.0)
    finally:
        session.close()
    assert _at_least(url, "gspl_actor_malformed_messages_total", 1)
    version = ct.metric(url, "gspl_actor_policy_version")
    assert version is not None and 1 <= version < FORGED_VERSION
    lag = ct.metric(url, "gspl_actor_policy_lag")  # against accepted weights only
    assert lag is not None and lag < 1000
    assert "rejected weights" in (c.tmp / actor.log).read_text()
    c.wait(
        "actor stepping after hostile weights",
        lambda: _at_least(url, "gspl_actor_env_steps_total", steps + 1),
    )
    assert ct.metric(url, "gspl_actor_policy_version") < FORGED_VERSION
    state = read_cluster(c.root / RUN)
    assert _one(state, "actor").pid == actor.pid and _one(state, "actor").restarts == 1
    assert _one(state, "learner").restarts == 0 and _one(state, "replay").restarts == 0


def _gspl(c: Cluster, *args: str) -> subprocess.CompletedProcess[str]:
    argv = ct.gspl(*args, "--run", RUN, "--root", str(c.root))
    return subprocess.run(argv, capture_output=True, text=True, timeout=90, cwd=c.tmp)


def _scale_to_zero(c: Cluster) -> None:
    actor = c.ready("actor")
    assert actor is not None
    scaled = _gspl(c, "scale", "--actors", "0")
    assert scaled.returncode == 0 and "scaling to 0 actors" in scaled.stdout, scaled.stderr

    def no_actor() -> bool:
        state = read_cluster(c.root / RUN)
        return state.actors_target == 0 and all(p.role != "actor" for p in state.processes)

    c.wait("actor retired", no_actor)
    assert not ct.running(actor.pid)
    assert "Traceback" not in (c.tmp / actor.log).read_text()


def _down(c: Cluster) -> None:
    pids = [p.pid for p in read_cluster(c.root / RUN).processes]
    down = _gspl(c, "down")
    assert down.returncode == 0, down.stdout + down.stderr
    assert c.supervisor.popen.wait(30) == 0
    assert not (c.root / RUN / "cluster.json").exists()
    for pid in pids:
        assert not ct.running(pid), f"pid {pid} still runs"
