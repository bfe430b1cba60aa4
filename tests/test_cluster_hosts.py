"""The deployed topology on simulated hosts: a `gspl router` with credentials and access
control on this host, replay and learner on host 0, an actor on host 1 (network
namespaces joined by veth links, see ``hosts_testing``).

One cluster goes through, in order: training through the router; 50 ms of latency with
1% loss on the actor's link (``latency_proxy``: slower, measured, not broken); a partition
of the actor's host (the actor buffers within its bound and resumes, and every episode
replay confirmed is stored); a router restart (everyone reconnects, training goes on);
and an intruder: a wrong password is refused, and with the actor's own password its
weights never reach the actor.
The measured rates are printed as one JSON line (run with ``-s`` to see it).
"""

from __future__ import annotations

import json
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import cluster_testing as ct
import hosts_testing as ht
import pytest
import zenoh
from latency_proxy import LatencyProxy

from common.bus import Credentials, Keys, zenoh_config
from common.config import ClusterConfig
from common.metrics import scrape
from common.run_secret import create_secret
from common.signed_replies import new_nonce

pytestmark = [
    pytest.mark.slow,
    pytest.mark.timeout(420),
    pytest.mark.skipif(bool(ht.available()), reason=ht.available() or "namespaces available"),
]
RUN = "hosts"
STARTUP_S = 90.0
PROGRESS_S = 90.0
WINDOW_INSERTS = 8  # inserts a rate is measured over
STALL_READS = 4  # equal env-step readings (ct.wait_for polls) that show the actor stopped
PASSWORDS = {"replay": "rp-1", "learner": "lp-2", "actor": "ap-3", "planner": "pp-4"}


def _url(host: ht.Host | None, proc: ct.Proc) -> str | None:
    url = ct.metrics_url(proc)
    if url is None or host is None:
        return url
    return url.replace("127.0.0.1", host.address)


def test_training_survives_latency_a_partition_and_a_router_restart(tmp_path: Path) -> None:
    port = ct.free_port()
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in PASSWORDS.items()))
    for user, password in PASSWORDS.items():
        (tmp_path / f"{user}.cred").write_text(f"{user}:{password}\n")
    root = tmp_path / "runs"
    create_secret(root / RUN)
    router_argv = ct.gspl(
        *("router", "--run", RUN, "--listen", f"tcp/0.0.0.0:{port}", "--users", str(users))
    )

    def service(host: ht.Host, role: str, router_port: int, *extra: str) -> list[str]:
        argv = ct.gspl(
            *(role, *extra, "--run", RUN, "--preset", "smoke", "--root", str(root)),
            *("--set", f"cluster.zenoh_router=tcp/{host.gateway}:{router_port}"),
            *("--set", "learner.publish_every_updates=2", "--set", "run.env_steps=100000"),
            *("--metrics-port", "9300"),
        )
        return host.command(argv, {"GSPL_ZENOH_CREDENTIALS_FILE": str(tmp_path / f"{role}.cred")})

    with ht.simulated_hosts(2) as (server, worker), ct.processes(tmp_path) as start:
        router = start("router", router_argv)
        ct.wait_for("router ready", lambda: "gspl router ready" in router.text(), STARTUP_S)
        # The actor's link to the router runs through a relay that can add latency and loss.
        link = LatencyProxy((worker.gateway, 0), ("127.0.0.1", port))
        replay = start("replay", service(server, "replay", port))
        learner = start("learner", service(server, "learner", port))
        actor = start("actor", service(worker, "actor", link.port, "--id", "0"))
        procs = {"router": router, "replay": replay, "learner": learner, "actor": actor}

        def logs() -> str:
            return "\n".join(f"--- {n}\n{p.text()[-1500:]}" for n, p in procs.items())

        replay_url = ct.wait_for("replay ready", lambda: _url(server, replay), STARTUP_S, logs)
        learner_url = ct.wait_for("learner ready", lambda: _url(server, learner), STARTUP_S, logs)
        actor_url = ct.wait_for("actor ready", lambda: _url(worker, actor), STARTUP_S, logs)

        def value(url: str, name: str) -> float:
            return ct.metric(url, name) or 0.0

        def grows(url: str, name: str, floor: float) -> float | None:
            now = value(url, name)
            return now if now > floor else None

        def inserts() -> float:
            return value(replay_url, "gspl_replay_inserts_total")

        def rate() -> float:
            """Inserts/s over the time the next ``WINDOW_INSERTS`` inserts take."""
            before, t0 = inserts(), time.monotonic()
            ct.wait_for(
                f"{WINDOW_INSERTS} inserts",
                lambda: inserts() >= before + WINDOW_INSERTS,
                PROGRESS_S,
                logs,
            )
            return (inserts() - before) / (time.monotonic() - t0)

        # 1. Training through the router.
        ct.wait_for(
            "learner updates",
            lambda: grows(learner_url, "gspl_learner_updates_total", 2),
            PROGRESS_S,
            logs,
        )
        ct.wait_for(
            "actor acts with new weights",
            lambda: grows(actor_url, "gspl_actor_policy_version", 0),
            PROGRESS_S,
            logs,
        )
        # 2. 50 ms of latency and 1% loss on the actor's link: a probe with the actor's
        # credentials times replay's status query over the same relay.
        via_link = ClusterConfig(zenoh_router=f"tcp/{worker.gateway}:{link.port}")
        probe = zenoh.open(
            zenoh_config(via_link, {"actor"}, Credentials("actor", PASSWORDS["actor"]))
        )

        def round_trip_ms() -> float:
            times = []
            for _ in range(9):
                t0 = time.monotonic()
                replies = probe.get(Keys(RUN).replay_status, attachment=new_nonce(), timeout=5)
                assert any(r.ok is not None for r in replies)
                times.append(1000 * (time.monotonic() - t0))
            return statistics.median(times)

        try:
            clean, clean_rtt = rate(), round_trip_ms()
            link.delay_s, link.loss = 0.05, 0.01
            slowed, slowed_rtt = rate(), round_trip_ms()
            slow_at = inserts()  # still inserting while slowed (however busy the machine)
            ct.wait_for(
                "inserts under latency",
                lambda: grows(replay_url, "gspl_replay_inserts_total", slow_at),
                PROGRESS_S,
                logs,
            )
            link.delay_s, link.loss = 0.0, 0.0
        finally:
            probe.close()
        # the relay holds each direction 50 ms: every round trip takes at least 100 ms
        assert slowed_rtt >= 100.0 and slowed_rtt > clean_rtt, (clean_rtt, slowed_rtt, logs())
        # 3. A partition of the actor's host.
        worker.cut()
        # The cut link carries no metrics either: read them on the host's own loopback.
        local = actor_url.replace(worker.address, "127.0.0.1")
        during = ct.wait_for(
            "an episode buffered during the partition",
            lambda: ht.in_host(worker, local, "gspl_actor_buffered_episodes") or None,
            PROGRESS_S,
            logs,
        )
        # The actor fills its bound and stops acting: its env steps stand still.
        last_steps: list[float] = []

        def stalled() -> bool:
            steps = ht.in_host(worker, local, "gspl_actor_env_steps_total")
            last_steps.append(steps)
            return len(last_steps) >= STALL_READS and len(set(last_steps[-STALL_READS:])) == 1

        ct.wait_for("the partitioned actor stops acting", stalled, PROGRESS_S, logs)
        assert ht.in_host(worker, local, "gspl_actor_buffered_episodes") <= 1  # one per simulator
        worker.heal()
        cut_at = inserts()
        ct.wait_for(
            "inserts resume after the partition",
            lambda: grows(replay_url, "gspl_replay_inserts_total", cut_at),
            PROGRESS_S,
            logs,
        )
        # 4. A router restart.
        assert router.stop() == 0
        router = procs["router"] = start("router-2", router_argv)
        ct.wait_for("router ready again", lambda: "gspl router ready" in router.text(), STARTUP_S)
        restart_at = inserts()
        ct.wait_for(
            "inserts resume after the router restart",
            lambda: grows(replay_url, "gspl_replay_inserts_total", restart_at),
            PROGRESS_S,
            logs,
        )
        updates_at = value(learner_url, "gspl_learner_updates_total")
        ct.wait_for(
            "updates resume",
            lambda: grows(learner_url, "gspl_learner_updates_total", updates_at),
            PROGRESS_S,
            logs,
        )
        # 5. An intruder holding the actor's credentials.
        cluster = ClusterConfig(zenoh_router=f"tcp/127.0.0.1:{port}")
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh_config(cluster, {"actor"}, Credentials("actor", "guessed")))
        intruder = zenoh.open(
            zenoh_config(cluster, {"actor"}, Credentials("actor", PASSWORDS["actor"]))
        )
        try:
            keys = Keys(RUN)
            for _ in range(5):
                intruder.put(keys.weights, b"\x00" * 64)
            # weights the learner publishes after the intruder's reach the actor: by then
            # the intruder's would have too, had the router let them through
            published = value(learner_url, "gspl_learner_weights_version")
            ct.wait_for(
                "the actor takes weights published after the intrusion",
                lambda: grows(actor_url, "gspl_actor_policy_version", published),
                PROGRESS_S,
                logs,
            )
        finally:
            intruder.close()
        page = scrape(actor_url)
        rejected = [v for k, v in page.items() if k.startswith("gspl_actor_weights_rejected_total")]
        assert sum(rejected) == 0  # dropped by the router's access control, never delivered
        assert value(actor_url, "gspl_actor_policy_version") <= value(
            learner_url, "gspl_learner_weights_version"
        )
        # Every episode the actor saw confirmed is in replay.
        confirmed = page["gspl_actor_episodes_confirmed_total"]
        assert inserts() >= confirmed > 0
        print(
            json.dumps(
                {
                    "status_round_trip_ms_clean": round(clean_rtt, 1),
                    "status_round_trip_ms_50ms_1pct_loss": round(slowed_rtt, 1),
                    "inserts_per_s_clean": round(clean, 3),
                    "inserts_per_s_50ms_1pct_loss": round(slowed, 3),
                    "slowdown": round(1 - slowed / clean, 3) if clean else None,
                    "buffered_during_partition": during,
                    "replay_inserts": inserts(),
                }
            )
        )
        link.close()
    text = "".join(p.text() for p in procs.values())
    assert "Traceback" not in text, logs()


def test_simulated_hosts_leave_a_stale_runs_subnet_alone() -> None:
    connect = "import socket, sys; socket.create_connection((sys.argv[1], int(sys.argv[2])), 2)"
    with ht.simulated_hosts(1) as (stale,):  # as a killed run leaves it: still holding 10.213.k
        taken = int(stale.address.split(".")[2])
        with ht.simulated_hosts(2) as hosts, socket.create_server(("0.0.0.0", 0)) as server:
            port = str(server.getsockname()[1])
            subnets = [int(h.address.split(".")[2]) for h in hosts]
            assert taken not in subnets and len(set(subnets)) == 2
            for host in hosts:  # each reaches this (the root) host over its own link
                argv = host.command([sys.executable, "-c", connect, host.gateway, port])
                assert subprocess.run(argv, capture_output=True, timeout=30).returncode == 0
