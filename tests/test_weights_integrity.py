"""Only the run's learner sets the actors' policy: the run secret, signed weights, and the
actor's checks (forged, unsigned, non-finite, stale and mis-shaped weights are rejected and
counted by reason; policy lag is measured against accepted weights only)."""

from __future__ import annotations

import os
import stat
from pathlib import Path

import numpy as np
import pytest
import torch
from prometheus_client import CollectorRegistry
from typer.testing import CliRunner

from common.config import load_config
from common.goal_graph import default_graph
from common.metrics import WEIGHTS_REJECT_REASONS, LearnerMetrics
from common.model import QNetwork
from common.run_dir import RunDir
from common.run_secret import (
    SECRET_BYTES,
    SECRET_ENV,
    SIGNATURE_OVERHEAD,
    RunKey,
    SecretError,
    Unauthenticated,
    create_secret,
    ensure_secret,
    load_secret,
    secret_path,
)
from common.wire import WeightsMessage, decode, encode, weights_message_bytes
from services.actor.service import ActorService
from services.actor.weights_inbox import WeightsInbox
from services.cli.main import app
from services.learner.service import LearnerService

RUN = "integrity"
KEY = RunKey(RUN, bytes(range(32)))
WRONG = RunKey(RUN, bytes(range(1, 33)))
GRAPH = default_graph()
CFG = load_config("smoke", overrides=[f"run.name={RUN}"])
NET = QNetwork(GRAPH.state_size, CFG.model.width, CFG.model.heightmap_max_m)
SHAPES = {name: tuple(t.shape) for name, t in NET.state_dict().items()}


def _message(version: int, poison: float | None = None) -> WeightsMessage:
    msg = WeightsMessage.from_state_dict(NET.state_dict(), version, version * 10)
    if poison is not None:
        name = next(iter(msg.tensors))
        msg.tensors[name].flat[0] = poison
    return msg


def _signed(version: int, key: RunKey = KEY, poison: float | None = None) -> bytes:
    return key.sign(encode(_message(version, poison)))


# -- the secret file ----------------------------------------------------------------------------


def test_secret_is_made_once_with_mode_0600_and_loaded(tmp_path: Path) -> None:
    run_path = tmp_path / "runs" / RUN
    path = create_secret(run_path)
    assert path == secret_path(run_path) == run_path / "secret.key"
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    secret = path.read_bytes()
    assert len(secret) == SECRET_BYTES
    assert create_secret(run_path) == path and path.read_bytes() == secret  # never overwritten
    assert load_secret(run_path, environ={}) == secret
    assert ensure_secret(run_path, environ={}) == secret
    assert RunKey.load(RUN, tmp_path / "runs", environ={}).secret == secret
    assert create_secret(tmp_path / "other").read_bytes() != secret


def test_an_exposed_or_damaged_secret_is_refused_naming_the_file(tmp_path: Path) -> None:
    path = create_secret(tmp_path)
    path.chmod(0o640)
    with pytest.raises(SecretError, match=f"{path}.*group or others.*0640.*chmod 600"):
        load_secret(tmp_path, environ={})
    with pytest.raises(SecretError, match="group or others"):
        create_secret(tmp_path)  # an existing file is checked, not replaced
    path.chmod(0o600)
    path.write_bytes(b"short")
    with pytest.raises(SecretError, match=f"{path}: the run secret holds 5 bytes, expected 32"):
        load_secret(tmp_path, environ={})
    path.unlink()
    with pytest.raises(SecretError, match=f"{path}: the run has no secret; `gspl up` makes one"):
        load_secret(tmp_path, environ={})
    os.symlink(tmp_path / "elsewhere", path)
    with pytest.raises(SecretError, match=str(path)):
        load_secret(tmp_path, environ={})


def test_the_environment_variable_names_a_secret_file(tmp_path: Path) -> None:
    mounted = tmp_path / "docker-secret"
    mounted.write_bytes(b"k" * 48)
    mounted.chmod(0o444)  # as an orchestrator mounts it: its mode is not ours to check
    env = {SECRET_ENV: str(mounted)}
    assert load_secret(tmp_path / "no-run", environ=env) == b"k" * 48
    assert ensure_secret(tmp_path / "run", environ=env) == b"k" * 48
    assert not secret_path(tmp_path / "run").exists()  # nothing made beside it
    with pytest.raises(SecretError, match=f"{tmp_path / 'absent'}: no such file.*{SECRET_ENV}"):
        load_secret(tmp_path, environ={SECRET_ENV: str(tmp_path / "absent")})
    (tmp_path / "tiny").write_bytes(b"x" * 8)
    with pytest.raises(SecretError, match="holds 8 bytes"):
        load_secret(tmp_path, environ={SECRET_ENV: str(tmp_path / "tiny")})


# -- signatures ---------------------------------------------------------------------------------


def test_signatures_bind_the_key_the_run_and_the_exact_bytes() -> None:
    body = encode(_message(2))
    signed = KEY.sign(body)
    assert bytes(KEY.verify(signed)) == body
    assert decode(KEY.verify(signed), expect=WeightsMessage).version == 2
    for bad, why in [
        (body, "not signed"),
        (b"", "not signed"),
        (WRONG.sign(body), "does not match"),
        (RunKey("other-run", KEY.secret).sign(body), "does not match"),
        (signed[:-1] + bytes([signed[-1] ^ 1]), "does not match"),
        (signed + b"\x00", "does not match"),
    ]:
        with pytest.raises(Unauthenticated, match=why):
            KEY.verify(bad)
    assert KEY.secret.hex() not in repr(KEY) and repr(KEY.secret) not in repr(KEY)
    with pytest.raises(ValueError, match="at least 32 bytes"):
        RunKey(RUN, b"short")


# -- the actor's checks -------------------------------------------------------------------------


class FakeLoop:
    """What ActorService._apply needs of an ActorLoop."""

    def __init__(self) -> None:
        self.version = -1
        self.loaded: list[WeightsMessage] = []

    def load(self, msg: WeightsMessage) -> None:
        self.loaded.append(msg)
        self.version = msg.version


def _actor() -> tuple[ActorService, WeightsInbox, FakeLoop]:
    actor = ActorService(CFG, 0, KEY, metrics_port=0)
    inbox = WeightsInbox(SHAPES, CFG.cluster.max_message_bytes, KEY, actor._rejected)
    return actor, inbox, FakeLoop()


def _sample(actor: ActorService, name: str, **labels: str) -> float | None:
    return actor.registry.get_sample_value(name, labels)


def _rejected(actor: ActorService) -> dict[str, float | None]:
    return {
        reason: _sample(actor, "gspl_actor_weights_rejected_total", reason=reason)
        for reason in WEIGHTS_REJECT_REASONS
    }


def test_forged_unsigned_nan_stale_and_misshaped_weights_are_rejected_by_reason() -> None:
    actor, inbox, loop = _actor()
    assert set(_rejected(actor).values()) == {0.0}  # every reason exported from the start
    assert inbox.offer(_signed(3)) and actor._apply(inbox, loop)
    assert loop.version == 3
    forged = _signed(1_000_027, WRONG, poison=float("nan"))
    assert not inbox.offer(forged)  # forged: right format, wrong key
    assert not inbox.offer(encode(_message(1_000_027, poison=float("nan"))))  # unsigned
    assert not inbox.offer(b"\x93not weights")  # junk is unsigned too
    assert not inbox.offer(_signed(4, poison=float("nan")))
    assert not inbox.offer(_signed(4, poison=float("-inf")))
    assert not inbox.offer(_signed(2))  # a genuine but older version, replayed
    other = QNetwork(GRAPH.state_size, CFG.model.width * 2, CFG.model.heightmap_max_m)
    wide = WeightsMessage.from_state_dict(other.state_dict(), 5, 50)
    assert not inbox.offer(KEY.sign(encode(wide)))
    assert not inbox.offer(KEY.sign(b"\x81\xa1v\x02"))  # signed, not a message
    assert _rejected(actor) == {
        "malformed": 1.0,
        "unauthenticated": 3.0,
        "stale_version": 1.0,
        "shape": 1.0,
        "non_finite": 2.0,
    }
    assert _sample(actor, "gspl_actor_malformed_messages_total") == 1.0
    assert inbox.take() is None and inbox.newest_version == 3
    assert not actor._apply(inbox, loop) and [m.version for m in loop.loaded] == [3]
    assert all(np.isfinite(arr).all() for arr in loop.loaded[0].tensors.values())


def _random_weights(net: QNetwork, version: int) -> WeightsMessage:
    """The network's tensors with random float32 values: what lz4 cannot compress."""
    rng = np.random.default_rng(version)
    tensors = {
        name: rng.standard_normal(tuple(t.shape)).astype(np.float32)
        for name, t in net.state_dict().items()
    }
    return WeightsMessage(version=version, updates=0, tensors=tensors)


def test_the_weights_bound_takes_the_network_and_refuses_a_wider_one_unread() -> None:
    limit = weights_message_bytes(SHAPES)
    assert len(encode(_random_weights(NET, 1))) <= limit
    other = QNetwork(GRAPH.state_size, CFG.model.width * 2, CFG.model.heightmap_max_m)
    wide = KEY.sign(encode(_random_weights(other, 2)))
    assert len(wide) > limit
    reasons: list[str] = []
    inbox = WeightsInbox(SHAPES, limit, KEY, lambda reason, detail: reasons.append(detail))
    assert not inbox.offer(wide) and reasons == [
        f"weights payload of {len(wide)} bytes exceeds {limit}"
    ]
    assert inbox.offer(KEY.sign(encode(_random_weights(NET, 3))))


def test_a_genuine_message_is_applied_and_lag_counts_only_accepted_versions() -> None:
    actor, inbox, loop = _actor()
    assert inbox.offer(_signed(5)) and actor._apply(inbox, loop)
    lag = "gspl_actor_policy_lag"
    assert _sample(actor, lag) == 0.0 and _sample(actor, "gspl_actor_policy_version") == 5.0
    for payload in (
        _signed(1_000_027, WRONG),
        encode(_message(1_000_027)),
        _signed(1_000_027, poison=float("nan")),
    ):
        assert not inbox.offer(payload)
        actor._apply(inbox, loop)
        assert _sample(actor, lag) == 0.0 and loop.version == 5
    assert inbox.offer(_signed(8))
    actor._apply(inbox, loop)
    assert loop.version == 8 and _sample(actor, lag) == 0.0
    assert inbox.offer(_signed(9))  # arrived, not yet acted with
    assert inbox.newest_version == 9 and inbox.newest_version - loop.version == 1
    assert not inbox.offer(_signed(9))  # the same version again (subscriber and query)
    assert _rejected(actor)["stale_version"] == 0.0
    taken = inbox.take()
    assert taken is not None and taken.version == 9
    assert _rejected(actor)["unauthenticated"] == 2.0 and _rejected(actor)["non_finite"] == 1.0


def test_the_actor_refuses_a_key_of_another_run() -> None:
    with pytest.raises(ValueError, match="not 'integrity'"):
        ActorService(CFG, 0, RunKey("elsewhere", KEY.secret))


# -- the learner --------------------------------------------------------------------------------


def _learner(tmp_path: Path, key: RunKey = KEY) -> LearnerService:
    run = RunDir(RUN, tmp_path)
    metrics = LearnerMetrics(CollectorRegistry())
    return LearnerService(CFG, run, GRAPH, metrics, torch.device("cpu"), key=key)


def test_the_learner_signs_its_weights_and_resumes_its_version_sequence(tmp_path: Path) -> None:
    learner = _learner(tmp_path)
    actor, inbox, loop = _actor()
    for _ in range(3):
        learner.publish()
    assert learner.version == 2
    assert decode(KEY.verify(learner._latest), expect=WeightsMessage).version == 2
    assert inbox.offer(learner._latest) and actor._apply(inbox, loop) and loop.version == 2
    learner.checkpoint()
    restarted = _learner(tmp_path)
    assert restarted.version == 2
    restarted.publish()
    assert inbox.offer(restarted._latest) and actor._apply(inbox, loop) and loop.version == 3
    impostor = _learner(tmp_path / "elsewhere", WRONG)
    for _ in range(5):
        impostor.publish()
    assert not inbox.offer(impostor._latest) and loop.version == 3
    with pytest.raises(ValueError, match="not 'integrity'"):
        _learner(tmp_path, RunKey("elsewhere", KEY.secret))


def test_a_learner_whose_weights_may_not_fit_a_message_stops_before_any_work(
    tmp_path: Path,
) -> None:
    need = weights_message_bytes(SHAPES) + SIGNATURE_OVERHEAD
    metrics = LearnerMetrics(CollectorRegistry())
    tight = load_config(
        "smoke", overrides=[f"run.name={RUN}", f"cluster.max_message_bytes={need - 1}"]
    )
    with pytest.raises(ValueError, match=f"up to {need} bytes.*max_message_bytes={need - 1}"):
        LearnerService(tight, RunDir(RUN, tmp_path), GRAPH, metrics, torch.device("cpu"), key=KEY)
    exact = load_config("smoke", overrides=[f"run.name={RUN}", f"cluster.max_message_bytes={need}"])
    learner = LearnerService(
        exact,
        RunDir(RUN, tmp_path),
        GRAPH,
        LearnerMetrics(CollectorRegistry()),
        torch.device("cpu"),
        key=KEY,
    )
    learner.publish()
    assert len(learner._latest) <= need


# -- the commands -------------------------------------------------------------------------------


def test_services_without_a_secret_stop_before_any_work(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.delenv(SECRET_ENV, raising=False)
    root = str(tmp_path / "runs")
    runner = CliRunner()
    for argv in (
        ["learner", "--run", RUN, "--root", root, "--preset", "smoke"],
        ["serve", "--roles", "replay,learner", "--run", RUN, "--root", root, "--preset", "smoke"],
        ["actor", "--id", "0", "--run", RUN, "--root", root, "--preset", "smoke"],
    ):
        result = runner.invoke(app, argv)
        assert result.exit_code == 2, result.output
        assert "the run has no secret" in result.stderr and "secret.key" in result.stderr
    assert not (tmp_path / "runs").exists()  # no run folder, no metrics port, no session
    made = runner.invoke(app, ["secret", "--run", RUN, "--root", root])
    assert made.exit_code == 0, made.output
    path = Path(made.stdout.strip())
    assert path == tmp_path / "runs" / RUN / "secret.key" and path.stat().st_size == 32
    path.chmod(0o644)
    up = runner.invoke(app, ["up", "--run", RUN, "--root", root, "--preset", "smoke", "--no-tui"])
    assert up.exit_code == 2 and "group or others" in up.stderr, up.output
    actor = runner.invoke(app, ["actor", "--id", "0", "--run", RUN, "--root", root])
    assert actor.exit_code == 2 and str(path) in actor.stderr
