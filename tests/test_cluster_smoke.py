"""Two-process smoke test of the distributed system on loopback, smoke preset.

Process 1 is ``gspl serve --roles replay,learner``, process 2 is ``gspl actor --id 0``.
Episodes must reach replay, the learner must update and publish a newer weights version
than the one the actor started from, and the actor must report per-goal attempts.
"""

from __future__ import annotations

from pathlib import Path

import cluster_testing as ct
import pytest

from common.metrics import scrape
from common.run_secret import create_secret

pytestmark = [pytest.mark.timeout(150), pytest.mark.slow]
STARTUP_S = 60.0
PROGRESS_S = 75.0


def test_serve_and_actor_train_together(tmp_path: Path) -> None:
    flags = [
        "--run",
        "smoke",
        "--preset",
        "smoke",
        "--set",
        f"cluster.zenoh_listen=tcp/127.0.0.1:{ct.free_port()}",
        "--set",
        "learner.publish_every_updates=2",
    ]
    create_secret(tmp_path / "runs" / "smoke")  # as `gspl up` does
    with ct.processes(tmp_path) as start:
        serve = start(
            "serve",
            ct.gspl(
                "serve",
                "--roles",
                "replay,learner",
                *flags,
                "--metrics-port",
                str(ct.free_port()),
                "--root",
                str(tmp_path / "runs"),
            ),
        )
        actor = start(
            "actor",
            ct.gspl(
                *("actor", "--id", "0", *flags, "--metrics-port", str(ct.free_port())),
                *("--root", str(tmp_path / "runs")),
            ),
        )

        def logs() -> str:
            return f"--- serve\n{serve.text()[-2000:]}\n--- actor\n{actor.text()[-2000:]}"

        serve_url = ct.wait_for("serve ready line", lambda: ct.metrics_url(serve), STARTUP_S, logs)
        actor_url = ct.wait_for("actor ready line", lambda: ct.metrics_url(actor), STARTUP_S, logs)
        first = ct.wait_for(
            "actor gets weights", lambda: ct.acting_version(actor.text()) or None, STARTUP_S, logs
        )
        start_version = first[0]

        def above(url: str, name: str, floor: float) -> float | None:
            value = ct.metric(url, name)
            return value if value is not None and value > floor else None

        ct.wait_for(
            "episodes stored in replay",
            lambda: above(serve_url, "gspl_replay_episodes", 0),
            PROGRESS_S,
            logs,
        )
        ct.wait_for(
            "learner updates",
            lambda: above(serve_url, "gspl_learner_updates_total", 0),
            PROGRESS_S,
            logs,
        )
        version = ct.wait_for(
            "actor acting with newer weights",
            lambda: above(actor_url, "gspl_actor_policy_version", start_version),
            PROGRESS_S,
            logs,
        )
        assert version > start_version
        page = scrape(actor_url)
        for kind in ("end_goal", "subgoal"):
            attempts = [
                v
                for k, v in page.items()
                if k.startswith("gspl_actor_goal_attempts_total{") and f'kind="{kind}"' in k
            ]
            assert attempts and sum(attempts) >= 1, f"no {kind} attempts on {actor_url}"
        assert page["gspl_actor_episodes_total"] >= 1
        assert serve.alive() and actor.alive()
        assert actor.stop() == 0
        assert serve.stop() == 0
    assert "Traceback" not in serve.text() + actor.text()
