"""The run's router: credentials admit only the run's roles, access control limits each role
to what it needs, TLS checks the router against the run's CA, and bad settings are named."""

from __future__ import annotations

import shutil
import subprocess
import time
from pathlib import Path

import pytest
import zenoh

from common.bus import (
    Credentials,
    CredentialsError,
    Keys,
    network_exposure,
    read_credentials,
    zenoh_config,
)
from common.config import ClusterConfig
from services.router.acl import ROLE_USERS, access_control
from services.router.service import RouterSettings, check_users_file, open_router
from tests.cluster_testing import free_port

RUN = "acl"
KEYS = Keys(RUN)
PASSWORDS = {role: f"{role}-pw-{i}" for i, role in enumerate(ROLE_USERS)}
DELIVERY_S = 3.0


def users_file(tmp: Path) -> Path:
    path = tmp / "users.txt"
    path.write_text("".join(f"{r}:{p}\n" for r, p in PASSWORDS.items()))
    return path


def client(
    endpoint: str, user: str | None, password: str | None = None, ca: str = ""
) -> zenoh.Session:
    cluster = ClusterConfig(zenoh_router=endpoint, zenoh_tls_ca=ca)
    creds = None if user is None else Credentials(user, password or PASSWORDS[user])
    return zenoh.open(zenoh_config(cluster, {user or "actor"}, creds))


def wait_for(predicate, timeout: float = DELIVERY_S) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return predicate()


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("router")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = open_router(RouterSettings(RUN, (endpoint,), users_file(tmp)))
    yield endpoint
    session.close()


def test_only_the_learner_may_put_weights(router):
    received: list[bytes] = []
    actor = client(router, "actor")
    learner = client(router, "learner")
    forger = client(router, "actor")
    try:
        actor.declare_subscriber(KEYS.weights, lambda s: received.append(s.payload.to_bytes()))
        assert wait_for(lambda: (learner.put(KEYS.weights, b"learner") or True) and received)
        forger.put(KEYS.weights, b"forged by an actor")
        learner.put(KEYS.weights, b"learner again")
        assert wait_for(lambda: b"learner again" in received)
        assert b"forged by an actor" not in received
    finally:
        for s in (actor, learner, forger):
            s.close()


def _answers(key: str, served: list[str], name: str):
    def reply(query: zenoh.Query) -> None:
        served.append(name)
        query.reply(key, name.encode())

    return reply


def _replies(session: zenoh.Session, key: str) -> list[bytes]:
    got = session.get(key, payload=b"request", timeout=1.0)
    return [r.ok.payload.to_bytes() for r in got if r.ok is not None]


@pytest.mark.parametrize(
    ("key", "impostor", "asker"),
    [(KEYS.episodes, "learner", "actor"), (KEYS.sample, "actor", "learner")],
)
def test_only_replay_serves_inserts_and_batches(router, key, impostor, asker):
    """An impostor's queryable is never asked; replay's is."""
    sessions = [client(router, "replay"), client(router, impostor), client(router, asker)]
    served: list[str] = []
    try:
        sessions[0].declare_queryable(key, _answers(key, served, "replay"))
        sessions[1].declare_queryable(key, _answers(key, served, "impostor"))
        assert wait_for(lambda: _replies(sessions[2], key) == [b"replay"])
        for _ in range(5):  # keep asking after the impostor's declaration had time to spread
            assert _replies(sessions[2], key) == [b"replay"]
        assert "impostor" not in served
    finally:
        for s in sessions:
            s.close()


def test_only_the_learner_serves_actions(router):
    """Central inference: an actor's act queryable is never asked; the learner's is."""
    sessions = [client(router, "learner"), client(router, "actor"), client(router, "actor")]
    served: list[str] = []
    try:
        sessions[0].declare_queryable(KEYS.act, _answers(KEYS.act, served, "learner"))
        sessions[1].declare_queryable(KEYS.act, _answers(KEYS.act, served, "impostor"))
        assert wait_for(lambda: _replies(sessions[2], KEYS.act) == [b"learner"])
        for _ in range(5):  # keep asking after the impostor's declaration had time to spread
            assert _replies(sessions[2], KEYS.act) == [b"learner"]
        assert "impostor" not in served
    finally:
        for s in sessions:
            s.close()


@pytest.mark.parametrize(
    ("asker", "key"),
    [
        ("actor", KEYS.sample),  # batches are the learner's
        ("learner", KEYS.episodes),  # inserts are the actors'
        ("actor", f"{KEYS.root}/replay/**"),  # a wildcard reaches nothing either
    ],
)
def test_a_role_cannot_ask_what_is_not_its_own(router, asker, key):
    replay, learner = client(router, "replay"), client(router, "learner")
    other = client(router, asker)
    served: list[str] = []
    try:
        for own in (KEYS.sample, KEYS.episodes):
            replay.declare_queryable(own, _answers(own, served, "replay"))
        # the positive control: the learner gets batches
        assert wait_for(lambda: _replies(learner, KEYS.sample) == [b"replay"])
        served.clear()
        assert _replies(other, key) == [] and served == []
    finally:
        for s in (replay, learner, other):
            s.close()


@pytest.mark.parametrize(
    ("user", "password"), [("actor", "wrong"), ("intruder", "x"), (None, None)]
)
def test_wrong_or_missing_credentials_are_refused(router, user, password):
    with pytest.raises(zenoh.ZError):
        client(router, user, password)


def test_the_acl_denies_by_default_and_names_every_role():
    acl = access_control(RUN)
    assert acl["enabled"] and acl["default_permission"] == "deny"
    assert {s["id"] for s in acl["subjects"]} == set(ROLE_USERS)
    puts = {
        (p["subjects"][0], r["flows"][0])
        for p in acl["policies"]
        for r in acl["rules"]
        if r["id"] in p["rules"] and r["messages"] == ["put"] and r["key_exprs"] == [KEYS.weights]
    }
    assert puts == {("learner", "ingress"), ("actor", "egress")}


def test_bad_router_settings_are_named(tmp_path):
    bad = tmp_path / "users.txt"
    bad.write_text("actor:pw\nroot:toor\n")
    with pytest.raises(ValueError, match=r"users.txt:2: user 'root' is not a role"):
        check_users_file(bad)
    bad.write_text("actor\n")
    with pytest.raises(ValueError, match="expected 'user:password'"):
        check_users_file(bad)
    with pytest.raises(ValueError, match="need --tls-cert and --tls-key"):
        open_router(RouterSettings(RUN, ("tls/127.0.0.1:1",)))
    creds = tmp_path / "actor.cred"
    creds.write_text("actor-without-password\n")
    with pytest.raises(CredentialsError, match="one line 'user:password'"):
        read_credentials(creds)
    with pytest.raises(CredentialsError, match="cluster.zenoh_router is not"):
        zenoh_config(ClusterConfig(), {"actor"}, Credentials("actor", "pw"))
    routed = ClusterConfig(zenoh_router="tcp/127.0.0.1:1")
    with pytest.raises(CredentialsError, match="must play that role alone"):
        zenoh_config(routed, {"replay", "learner"}, Credentials("replay", "pw"))
    with pytest.raises(CredentialsError, match="must play that role alone"):
        zenoh_config(routed, {"learner"}, Credentials("actor", "pw"))
    creds.write_text("actor:pw\nlearner:pw\n")
    with pytest.raises(CredentialsError, match="one line"):
        read_credentials(creds)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make certificates")
def test_tls_router_is_checked_against_the_run_ca(tmp_path):
    script = Path(__file__).resolve().parent.parent / "deploy" / "make-secrets.sh"
    secrets = tmp_path / "secrets"
    subprocess.run(["sh", str(script), str(secrets), "localhost"], check=True, capture_output=True)
    endpoint = f"tls/localhost:{free_port()}"
    settings = RouterSettings(
        RUN, (endpoint,), secrets / "users.txt", secrets / "router.pem", secrets / "router.key"
    )
    session = open_router(settings)
    try:
        password = read_credentials(secrets / "actor.cred").password
        ok = client(endpoint, "actor", password, ca=str(secrets / "ca.pem"))
        ok.close()
        with pytest.raises(zenoh.ZError):  # a certificate that is not the run's CA
            client(endpoint, "actor", password, ca=str(secrets / "router.pem"))
    finally:
        session.close()


@pytest.mark.parametrize(
    ("listen", "exposed"),
    [
        ("tcp/127.0.0.1:7447", False),
        ("tcp/127.5.0.1:7447", False),
        ("tcp/[::1]:7447", False),
        ("tcp/localhost:7447", False),
        ("tcp/0.0.0.0:7447", True),
        ("tcp/[::]:7447", True),
        ("tcp/10.0.0.2:7447", True),
        ("tcp/trainhost:7447", True),
        ("tcp/0.0.0.0:7447#iface=eth0", True),
        ("unixsock-stream/tmp/gspl.sock", False),
    ],
)
def test_peer_mode_beyond_loopback_is_warned_of(listen: str, exposed: bool) -> None:
    peer = ClusterConfig(zenoh_listen=listen)
    warning = network_exposure(peer, {"replay", "learner"})
    assert bool(warning) is exposed and (not exposed or listen in warning)
    assert network_exposure(peer, {"actor"}) == ""  # actors listen on loopback only
    routed = ClusterConfig(zenoh_listen=listen, zenoh_router="tcp/10.0.0.1:7447")
    assert network_exposure(routed, {"replay"}) == ""
