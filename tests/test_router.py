"""The run's router: credentials admit only the run's roles, access control limits each role
to what it needs, TLS checks the router against the run's CA, and bad settings are named."""

from __future__ import annotations

import shutil
import subprocess
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common.bus import Credentials, CredentialsError, Keys, read_credentials, zenoh_config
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
    return zenoh.open(zenoh_config(cluster, {"client"}, creds))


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
        forger.put(KEYS.weights_latest, b"forged by an actor")
        learner.put(KEYS.weights, b"learner again")
        assert wait_for(lambda: b"learner again" in received)
        assert b"forged by an actor" not in received
    finally:
        for s in (actor, learner, forger):
            s.close()


def test_only_replay_serves_episode_inserts(router):
    replay, impostor, actor = (
        client(router, "replay"),
        client(router, "learner"),
        client(router, "actor"),
    )
    served: list[str] = []

    def answer(name: str):
        def reply(query: zenoh.Query) -> None:
            served.append(name)
            query.reply(KEYS.episodes, name.encode())

        return reply

    try:
        replay.declare_queryable(KEYS.episodes, answer("replay"))
        impostor.declare_queryable(KEYS.episodes, answer("impostor"))

        def replies() -> list[bytes]:
            got = actor.get(KEYS.episodes, payload=b"episode", timeout=1.0)
            return [r.ok.payload.to_bytes() for r in got if r.ok is not None]

        assert wait_for(lambda: replies() == [b"replay"])
        assert "impostor" not in served
    finally:
        for s in (replay, impostor, actor):
            s.close()


def test_an_actor_cannot_ask_for_batches(router):
    replay, actor = client(router, "replay"), client(router, "actor")
    asked = threading.Event()
    try:
        replay.declare_queryable(
            KEYS.sample, lambda q: (asked.set(), q.reply(KEYS.sample, b"batch"))
        )
        time.sleep(0.5)
        got = list(actor.get(KEYS.sample, payload=b"give", timeout=1.0))
        assert not any(r.ok is not None for r in got) and not asked.is_set()
    finally:
        replay.close()
        actor.close()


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


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl to make certificates")
def test_tls_router_is_checked_against_the_run_ca(tmp_path):
    script = Path(__file__).resolve().parent.parent / "deploy" / "make-secrets.sh"
    subprocess.run(["sh", str(script), str(tmp_path), "localhost"], check=True, capture_output=True)
    endpoint = f"tls/localhost:{free_port()}"
    settings = RouterSettings(
        RUN, (endpoint,), tmp_path / "users.txt", tmp_path / "router.pem", tmp_path / "router.key"
    )
    session = open_router(settings)
    try:
        password = read_credentials(tmp_path / "actor.cred").password
        ok = client(endpoint, "actor", password, ca=str(tmp_path / "ca.pem"))
        ok.close()
        with pytest.raises(zenoh.ZError):  # a certificate that is not the run's CA
            client(endpoint, "actor", password, ca=str(tmp_path / "router.pem"))
    finally:
        session.close()
