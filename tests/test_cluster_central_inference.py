"""`gspl up --set cluster.inference=central` end to end (smoke preset, 2 actors): the actors
act through the learner's inference role, their episodes record the weights versions it
answered with as the learner publishes, and the run finishes at its budget."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import cluster_testing as ct
import pytest

from common.run_dir import RunDir
from services.replay.segments import read_segments

pytestmark = [pytest.mark.timeout(120), pytest.mark.slow]
STEPS = 120  # past learning_starts (40): a handful of publishes, about 15 s on 2 idle cores
REPO = Path(__file__).resolve().parents[1]


def test_up_with_central_inference_finishes_the_run(tmp_path: Path) -> None:
    root = tmp_path / "runs"
    argv = ct.gspl(
        "up", "--run", "central", "--actors", "2", "--preset", "smoke", "--no-tui",
        "--steps", str(STEPS), "--root", str(root),
        "--set", "cluster.inference=central",
        "--set", f"cluster.zenoh_listen=tcp/127.0.0.1:{ct.free_port()}",
        "--set", f"cluster.metrics_port={ct.free_port()}",
    )  # fmt: skip
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=110)
    assert done.returncode == 0, done.stderr[-3000:]
    run = RunDir("central", root)
    summary = json.loads(run.finished.read_text())
    assert summary["env_steps"] >= STEPS
    assert summary["updates_per_env_step"] == pytest.approx(0.4, rel=0.15)
    versions = {m.policy_version for m in read_segments(run.replay)}
    assert 0 in versions and max(versions) >= 1  # the role follows the learner's publishes
    for ident in (0, 1):
        log = (run.path / "logs" / f"actor-{ident}.log").read_text()
        assert "acting with the inference role" in log and "actions from learner" in log
        assert "Traceback" not in log
    assert "Traceback" not in (run.path / "logs" / "learner-0.log").read_text()
