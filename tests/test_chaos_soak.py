"""`gspl bench chaos`: the actors' ack log digests what replay digests, the driver's draws,
the router topology's launch lines and credentials, and a short soak (a kill every 6-12 s)
in each topology whose every check passes."""

from __future__ import annotations

import json
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from common.bus import CREDENTIALS_ENV, read_credentials
from common.config import load_config
from common.episode_digest import payload_digest
from common.goal_graph import default_graph
from common.wire import EpisodeMessage, decode, encode
from services.actor.ack_log import ack_log_path, open_ack_log, read_acks, with_ack_log
from services.actor.outbox import InsertResult
from services.bench.chaos import (
    ROLES,
    ChaosDriver,
    check_topology,
    default_kill_every,
    parse_kill_every,
    sized_budget,
    soak_spec,
)
from services.replay.synthetic import synthetic_episode
from services.router.service import check_users_file

REPO = Path(__file__).resolve().parents[1]


def _payload(seed: int) -> bytes:
    graph = default_graph()
    episode = synthetic_episode(np.random.default_rng(seed), graph, 3)
    return encode(EpisodeMessage(episode, 0, 0, seed, 3, seed, 0.5, 0.04))


def test_the_ack_log_digests_what_replay_digests(tmp_path: Path) -> None:
    cfg = load_config("smoke", overrides=["cluster.ack_log=true"])
    payloads = [_payload(seed) for seed in range(3)]
    replies = iter(["stored", "refused", "stored"])
    with open_ack_log(cfg, tmp_path, 2) as acks:
        send = with_ack_log(acks, lambda p: InsertResult(next(replies)))  # type: ignore[arg-type]
        for payload in payloads:
            send(payload)
    with ack_log_path(tmp_path, 2).open("a") as log:
        log.write("0123abc")  # a line cut short by a SIGKILL is not claimed
    digests = [payload_digest(p).hex() for p in payloads]
    assert read_acks(tmp_path) == [digests[0], digests[2]]
    # replay digests its own encoding of the decoded episode: the same bytes
    assert all(encode(decode(p, expect=EpisodeMessage)) == p for p in payloads)


def test_no_ack_log_unless_configured(tmp_path: Path) -> None:
    with open_ack_log(load_config("smoke"), tmp_path, 0) as acks:
        assert acks is None
    assert not (tmp_path / "acks").exists()


def test_kill_ranges_and_budget() -> None:
    assert default_kill_every(30) == (30.0, 90.0)
    assert default_kill_every(2) == (6.0, 18.0)
    assert parse_kill_every("5-12") == (5.0, 12.0)
    for bad in ("12-5", "x", "0-3"):
        with pytest.raises(ValueError, match="--kill-every"):
            parse_kill_every(bad)
    assert sized_budget("smoke", 30) > sized_budget("smoke", 2) > 0
    with pytest.raises(ValueError, match="--preset"):
        sized_budget("paper", 30)


def test_every_round_of_three_kills_hits_every_role() -> None:
    driver = ChaosDriver(None, (1.0, 2.0), seed=7)  # type: ignore[arg-type]
    draws = [driver._draw() for _ in range(9)]
    for start in range(0, 9, 3):
        assert {d.partition("-")[0] for d in draws[start : start + 3]} == set(ROLES)
    again = ChaosDriver(None, (1.0, 2.0), seed=7)  # type: ignore[arg-type]
    assert [again._draw() for _ in range(9)] == draws


def test_the_router_is_killed_once_in_the_first_round() -> None:
    driver = ChaosDriver(None, (1.0, 2.0), seed=3, router=True)  # type: ignore[arg-type]
    draws = [driver._draw().partition("-")[0] for _ in range(10)]
    assert sorted(draws[:4]) == sorted([*ROLES, "router"])
    assert draws.count("router") == 1
    assert driver.roles == (*ROLES, "router")
    with pytest.raises(ValueError, match="--topology"):
        check_topology("mesh")


def test_the_router_topology_launches_clients_with_their_own_credentials(tmp_path: Path) -> None:
    cfg = load_config("smoke", overrides=["cluster.zenoh_listen=tcp/127.0.0.1:17999"])
    spec = soak_spec(cfg, "smoke", [], tmp_path, "router")
    assert spec.router is not None
    spec.router.ensure_credentials()
    router = spec.argv("router", 0, 9100)
    assert router[router.index("--listen") + 1] == "tcp/127.0.0.1:17999"
    users = Path(router[router.index("--users") + 1])
    assert sorted(check_users_file(users)) == sorted(ROLES)
    for role in ROLES:
        assert "cluster.zenoh_router=tcp/127.0.0.1:17999" in spec.argv(role, 0, 9101)
        cred = Path(spec.environment(role)[CREDENTIALS_ENV])
        assert read_credentials(cred).user == role
        assert stat.S_IMODE(cred.stat().st_mode) == 0o600
        assert f"{role}:{read_credentials(cred).password}" in users.read_text()
    before = users.read_bytes()
    spec.router.ensure_credentials()  # a folder that holds them all is kept
    assert users.read_bytes() == before
    assert CREDENTIALS_ENV not in soak_spec(cfg, "smoke", [], tmp_path, "peer").environment("actor")


@pytest.mark.slow
@pytest.mark.timeout(330)
@pytest.mark.parametrize("topology", ["peer", "router"])
def test_a_short_soak_passes_every_check(topology: str) -> None:
    argv = [sys.executable, "-m", "services.cli.main", "bench", "chaos", "--topology", topology]
    argv += ["--preset", "smoke", "--minutes", "4", "--steps", "1500", "--kill-every", "6-12"]
    argv += ["--seed", "0"]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=300)
    result = json.loads(done.stdout.strip().splitlines()[-1])
    failed = [name for name, ok in result["checks"].items() if not ok]
    assert not failed, f"failed checks {failed}: {json.dumps(result)}\n{done.stderr[-3000:]}"
    assert result["episodes_acknowledged"] > 0 and result["duplicates"] == 0
    assert result["topology"] == topology
    if topology == "router":
        assert result["kills"]["router"] == 1 and result["checks"]["clients_reconnected"]
    assert done.returncode == 0
