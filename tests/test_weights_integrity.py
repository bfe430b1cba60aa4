"""Only the run's learner sets the actors' policy: the run's key files, sealed weights, and
the actor's checks (forged, unsigned, non-finite, stale and mis-shaped weights are rejected
and counted by reason; policy lag is measured against accepted weights only)."""

from __future__ import annotations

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
    KEY_ROLES,
    RunKeys,
    SecretError,
    create_secret,
    ensure_secret,
    key_env,
    key_path,
    load_signer,
    public_path,
)
from common.signed_weights import BROADCAST, OVERHEAD, Stamp, open_weights, seal_weights
from common.signing import Signer, Unauthenticated, digest
from common.wire import WeightsMessage, decode, encode, weights_message_bytes
from services.actor.service import ActorService
from services.actor.weights_inbox import WeightsInbox
from services.cli.main import app
from services.learner.service import LearnerService

RUN = "integrity"
KEYS = RunKeys.generate(RUN)
LEARNER = KEYS.signer("learner")
WRONG = Signer.generate(RUN)
ACTOR_KEYS = RunKeys(RUN, KEYS.learner_public, KEYS.replay_public)
"""What an actor holds: public keys only."""
INCARNATION = bytes(range(16))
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


def _sealed(body: bytes, version: int, signer: Signer = LEARNER, nonce: bytes = BROADCAST) -> bytes:
    return seal_weights(signer, Stamp(INCARNATION, version, nonce), digest(body), body)


def _signed(version: int, signer: Signer = LEARNER, poison: float | None = None) -> bytes:
    return _sealed(encode(_message(version, poison)), version, signer)


def _confirm(inbox: WeightsInbox, version: int) -> bool:
    """Offer a fresh reply (version ``version``), as to the actor's first query."""
    return inbox.offer(_sealed(encode(_message(version)), version, nonce=inbox.ask()))


# -- the key files ------------------------------------------------------------------------------


def test_key_pairs_are_made_once_private_mode_0600_and_loaded(tmp_path: Path) -> None:
    run_path = tmp_path / "runs" / RUN
    paths = create_secret(run_path)
    assert paths == [
        p for role in KEY_ROLES for p in (key_path(run_path, role), public_path(run_path, role))
    ]
    assert [p.name for p in paths] == ["learner.key", "learner.pub", "replay.key", "replay.pub"]
    for role in KEY_ROLES:
        assert stat.S_IMODE(key_path(run_path, role).stat().st_mode) == 0o600
    before = [p.read_bytes() for p in paths]
    assert create_secret(run_path) == paths and [p.read_bytes() for p in paths] == before
    ensure_secret(run_path, environ={})
    actor = RunKeys.load(RUN, tmp_path / "runs", environ={})
    assert actor.learner is None and actor.replay is None  # public keys only
    learner = RunKeys.load(RUN, tmp_path / "runs", ["learner"], environ={})
    assert learner.replay is None and learner.learner is not None
    body = encode(_message(1))
    sealed = seal_weights(learner.signer("learner"), Stamp(INCARNATION, 1), digest(body), body)
    assert bytes(open_weights(actor.learner_public, sealed)[1]) == body
    with pytest.raises(ValueError, match="replay private key"):
        actor.signer("replay")
    assert create_secret(tmp_path / "other")[0].read_bytes() != before[0]


def test_an_exposed_damaged_or_mismatched_key_is_refused_naming_the_file(tmp_path: Path) -> None:
    paths = create_secret(tmp_path / RUN)
    private, public = paths[0], paths[1]
    private.chmod(0o640)
    with pytest.raises(SecretError, match=f"{private}.*group or others.*0640.*chmod 600"):
        RunKeys.load(RUN, tmp_path, ["learner"], environ={})
    with pytest.raises(SecretError, match="group or others"):
        create_secret(tmp_path / RUN)  # an existing file is checked, not replaced
    private.chmod(0o600)
    public.unlink()
    public.write_bytes(Signer.generate(RUN).verifier.to_pem())
    with pytest.raises(SecretError, match=f"{public}: not the public key of {private}"):
        create_secret(tmp_path / RUN)
    private.write_bytes(b"short")
    with pytest.raises(SecretError, match=f"{private}: not an Ed25519 private key"):
        load_signer(RUN, tmp_path / RUN, "learner", environ={})
    private.unlink()
    with pytest.raises(SecretError, match=f"{private}: no such file.*`gspl up` makes"):
        load_signer(RUN, tmp_path / RUN, "learner", environ={})


def test_environment_variables_name_key_files(tmp_path: Path) -> None:
    made = create_secret(tmp_path / "made")
    for path in made:
        path.chmod(0o444)  # as an orchestrator mounts it: its mode is not ours to check
    env = {key_env("learner", True): str(made[0]), key_env("replay", False): str(made[3])}
    env[key_env("learner", False)] = str(made[1])
    keys = RunKeys.load(RUN, tmp_path / "no-run", ["learner"], environ=env)
    assert keys.learner is not None and keys.learner_public.to_pem() == made[1].read_bytes()
    every = {
        key_env(r, p): str(key_path(made[0].parent, r) if p else public_path(made[0].parent, r))
        for r in KEY_ROLES
        for p in (True, False)
    }
    ensure_secret(tmp_path / "run", environ=every)  # gspl up loads every key
    assert not (tmp_path / "run").exists()  # nothing made beside them
    assert key_env("replay", True) == "GSPL_REPLAY_KEY_FILE"
    with pytest.raises(SecretError, match=f"{tmp_path / 'absent'}: no such file.*GSPL_LEARNER"):
        load_signer(RUN, tmp_path, "learner", {key_env("learner", True): str(tmp_path / "absent")})


# -- signatures ---------------------------------------------------------------------------------


def test_signatures_bind_the_key_the_run_the_stamp_and_the_exact_bytes() -> None:
    body = encode(_message(2))
    signed = _sealed(body, 2)
    stamp, opened = open_weights(KEYS.learner_public, signed)
    assert bytes(opened) == body and stamp == Stamp(INCARNATION, 2)
    assert decode(opened, expect=WeightsMessage).version == 2
    other_run = Signer("other-run", LEARNER.private)
    tampered_stamp = bytearray(signed)
    tampered_stamp[8 + 64 + 16 + 7] ^= 1  # the stamp's version
    for bad, why in [
        (body, "not signed"),
        (b"", "not signed"),
        (_sealed(body, 2, WRONG), "does not match"),
        (_sealed(body, 2, other_run), "does not match"),
        (signed[:-1] + bytes([signed[-1] ^ 1]), "does not match"),
        (signed + b"\x00", "does not match"),
        (bytes(tampered_stamp), "does not match"),
    ]:
        with pytest.raises(Unauthenticated, match=why):
            open_weights(KEYS.learner_public, bad)
    assert LEARNER.to_pem().decode() not in repr(LEARNER)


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
    actor = ActorService(CFG, 0, ACTOR_KEYS, metrics_port=0)
    inbox = WeightsInbox(
        SHAPES, CFG.cluster.max_message_bytes, ACTOR_KEYS.learner_public, actor._rejected
    )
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
    assert _confirm(inbox, 3) and actor._apply(inbox, loop)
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
    assert not inbox.offer(_sealed(encode(wide), 5))
    assert not inbox.offer(_sealed(b"\x81\xa1v\x02", 5))  # signed, not a message
    assert not inbox.offer(_sealed(encode(_message(6)), 7))  # signed as another version
    assert _rejected(actor) == {
        "malformed": 2.0,
        "unauthenticated": 3.0,
        "unknown_nonce": 0.0,
        "stale_incarnation": 0.0,
        "stale_version": 1.0,
        "shape": 1.0,
        "non_finite": 2.0,
    }
    assert _sample(actor, "gspl_actor_malformed_messages_total") == 2.0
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
    wide = _sealed(encode(_random_weights(other, 2)), 2)
    assert len(wide) > limit
    reasons: list[str] = []
    inbox = WeightsInbox(
        SHAPES, limit, KEYS.learner_public, lambda reason, detail: reasons.append(detail)
    )
    assert not inbox.offer(wide) and reasons == [
        f"weights payload of {len(wide)} bytes exceeds {limit}"
    ]
    body = encode(_random_weights(NET, 3))
    assert inbox.offer(_sealed(body, 3, nonce=inbox.ask()))


def test_a_genuine_message_is_applied_and_lag_counts_only_accepted_versions() -> None:
    actor, inbox, loop = _actor()
    assert _confirm(inbox, 5) and actor._apply(inbox, loop)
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
        ActorService(CFG, 0, RunKeys.generate("elsewhere"))


# -- the learner --------------------------------------------------------------------------------


def _learner(tmp_path: Path, keys: RunKeys = KEYS) -> LearnerService:
    run = RunDir(RUN, tmp_path)
    metrics = LearnerMetrics(CollectorRegistry())
    return LearnerService(CFG, run, GRAPH, metrics, torch.device("cpu"), key=keys)


def _broadcast(learner: LearnerService) -> bytes:
    """The learner's last broadcast payload."""
    assert learner._latest is not None
    stamp, body, body_digest = learner._latest
    return seal_weights(learner.signer, stamp, body_digest, body)


def test_the_learner_signs_its_weights_and_resumes_its_version_sequence(tmp_path: Path) -> None:
    learner = _learner(tmp_path)
    actor, inbox, loop = _actor()
    for _ in range(3):
        learner.publish()
    assert learner.version == 2
    stamp, body = open_weights(KEYS.learner_public, _broadcast(learner))
    assert stamp == Stamp(learner.incarnation, 2) and len(learner.incarnation) == 16
    assert decode(body, expect=WeightsMessage).version == 2
    assert not inbox.offer(_broadcast(learner))  # before a fresh reply confirms the learner
    assert inbox.wants_confirmation
    learner.checkpoint()
    restarted = _learner(tmp_path)
    assert restarted.version == 2 and restarted.incarnation != learner.incarnation
    restarted.publish()
    assert set(_rejected(actor).values()) == {0.0}  # the learner's own: not counted
    impostor = _learner(tmp_path / "elsewhere", RunKeys.generate(RUN))
    for _ in range(5):
        impostor.publish()
    assert not inbox.offer(_broadcast(impostor)) and loop.version == -1
    assert _rejected(actor)["unauthenticated"] == 1.0
    with pytest.raises(ValueError, match="not 'integrity'"):
        _learner(tmp_path, RunKeys.generate("elsewhere"))
    with pytest.raises(ValueError, match="learner private key"):
        _learner(tmp_path, ACTOR_KEYS)


def test_a_learner_whose_weights_may_not_fit_a_message_stops_before_any_work(
    tmp_path: Path,
) -> None:
    need = weights_message_bytes(SHAPES) + OVERHEAD
    metrics = LearnerMetrics(CollectorRegistry())
    tight = load_config(
        "smoke", overrides=[f"run.name={RUN}", f"cluster.max_message_bytes={need - 1}"]
    )
    with pytest.raises(ValueError, match=f"up to {need} bytes.*max_message_bytes={need - 1}"):
        LearnerService(tight, RunDir(RUN, tmp_path), GRAPH, metrics, torch.device("cpu"), key=KEYS)
    exact = load_config("smoke", overrides=[f"run.name={RUN}", f"cluster.max_message_bytes={need}"])
    learner = LearnerService(
        exact,
        RunDir(RUN, tmp_path),
        GRAPH,
        LearnerMetrics(CollectorRegistry()),
        torch.device("cpu"),
        key=KEYS,
    )
    learner.publish()
    assert len(_broadcast(learner)) <= need


# -- the commands -------------------------------------------------------------------------------


def test_services_without_their_keys_stop_before_any_work(tmp_path: Path, monkeypatch) -> None:
    for role in KEY_ROLES:
        for private in (True, False):
            monkeypatch.delenv(key_env(role, private), raising=False)
    root = str(tmp_path / "runs")
    runner = CliRunner()
    for argv, missing in (
        (["learner", "--run", RUN, "--root", root, "--preset", "smoke"], "learner.key"),
        (["replay", "--run", RUN, "--root", root, "--preset", "smoke"], "replay.key"),
        (["serve", "--roles", "replay,learner", "--run", RUN, "--root", root], "learner.key"),
        (["actor", "--id", "0", "--run", RUN, "--root", root, "--preset", "smoke"], "learner.pub"),
    ):
        result = runner.invoke(app, argv)
        assert result.exit_code == 2, result.output
        assert "no such file" in result.stderr and missing in result.stderr
        assert "`gspl up` makes the run's keys" in result.stderr
    assert not (tmp_path / "runs").exists()  # no run folder, no metrics port, no session
    made = runner.invoke(app, ["secret", "--run", RUN, "--root", root])
    assert made.exit_code == 0, made.output
    paths = [Path(line) for line in made.stdout.split()]
    assert paths == create_secret(tmp_path / "runs" / RUN)  # made once
    paths[0].chmod(0o644)
    up = runner.invoke(app, ["up", "--run", RUN, "--root", root, "--preset", "smoke", "--no-tui"])
    assert up.exit_code == 2 and "group or others" in up.stderr, up.output
    learner = runner.invoke(app, ["learner", "--run", RUN, "--root", root])
    assert learner.exit_code == 2 and str(paths[0]) in learner.stderr
