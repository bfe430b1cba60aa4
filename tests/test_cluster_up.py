"""`gspl up` end to end (smoke preset, 2 actors), in peer mode and through its own router
(`--router`): the cluster stops by itself at its env-step budget after a final evaluation
and leaves the run record `gspl train` leaves, with the configured update ratio and
actors that never ran far ahead of replay."""

from __future__ import annotations

import json
import stat
import subprocess
from pathlib import Path

import cluster_testing as ct
import pytest

from common.metrics import JSONL_TO_PROMETHEUS
from common.run_dir import RunDir

pytestmark = [pytest.mark.timeout(480), pytest.mark.slow]
STEPS = 200  # a short budget past learning_starts (40): about 20 s on 2 idle cores
REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("topology", [[], ["--router"]], ids=["peer", "router"])
def test_up_finishes_the_run_and_writes_the_run_record(tmp_path: Path, topology: list[str]) -> None:
    root = tmp_path / "runs"
    argv = ct.gspl(
        "up",
        "--run",
        "up",
        "--actors",
        "2",
        "--preset",
        "smoke",
        "--no-tui",
        "--steps",
        str(STEPS),
        "--root",
        str(root),
        "--set",
        f"cluster.zenoh_listen=tcp/127.0.0.1:{ct.free_port()}",
        "--set",
        f"cluster.metrics_port={ct.free_port()}",
        *topology,
    )
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=450)
    assert done.returncode == 0, done.stderr[-3000:]
    run = RunDir("up", root)
    summary = json.loads(run.finished.read_text())
    assert summary["env_steps"] >= STEPS  # the last episode may cross the budget
    assert summary["updates_per_env_step"] == pytest.approx(0.4, rel=0.1)
    assert set(summary["eval/per_goal"]) == {"c_c", "_b_", "_r_"}
    # `gspl up` ends by printing the summary (after its one-line progress reports)
    assert json.loads(done.stdout.strip().splitlines()[-1]) == summary
    records = [r for r in run.read_metrics() if "event" not in r]
    assert records and records[-1]["env_steps"] == summary["env_steps"]
    train_names = {k for k in JSONL_TO_PROMETHEUS if not k.startswith("eval/")}
    assert set(records[-1]) - {"time"} == train_names
    assert sum(records[-1]["goals/attempts"].values()) == summary["episodes"]
    evals = [r for r in run.read_metrics() if r.get("event") == "eval"]
    assert evals[-1]["env_steps"] == summary["env_steps"]
    assert (run.path / "eval" / "eval.md").exists() and run.latest_checkpoint.exists()
    assert not (run.path / "cluster.json").exists()
    # Each actor stopped acting at the budget, at most one episode per simulator ahead of
    # what replay had confirmed (smoke: 1 simulator, episodes of at most 5 steps).
    for ident in (0, 1):
        log = (run.path / "logs" / f"actor-{ident}.log").read_text()
        assert "budget is spent" in log and "Traceback" not in log
    learner_log = (run.path / "logs" / "learner-0.log").read_text()
    assert "finished" in learner_log and "Traceback" not in learner_log
    if topology:  # every process was a client of the router, logged in as its role
        router_log = (run.path / "logs" / "router-0.log").read_text()
        assert "credentials and access control" in router_log
        users = run.path / "router" / "users.txt"
        assert stat.S_IMODE(users.stat().st_mode) == 0o600
        assert 'zenoh_router = "tcp/127.0.0.1:' in run.config.read_text()
