"""`gspl bench gpu-check --tiny`: every step of the GPU node check runs on the CPU at toy
sizes and lands in one JSON file; an existing file is not overwritten unasked."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.hardware import cpu_identity

REPO = Path(__file__).resolve().parents[1]
GSPL = [sys.executable, "-m", "services.cli.main", "bench", "gpu-check"]


@pytest.mark.slow
@pytest.mark.timeout(420)
def test_the_tiny_check_runs_every_step(tmp_path: Path) -> None:
    out = tmp_path / "check.json"
    done = subprocess.run(
        [*GSPL, "--tiny", "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=400
    )
    result = json.loads(out.read_text())
    failed = {k: result[k] for k in ("learner_b32", "learner_b128", "replay_learn", "up")}
    assert done.returncode == 0 and result["passed"], json.dumps(failed)[-3000:]
    assert result["mode"] == "tiny" and result["device"] == "cpu"
    batches = [result[k]["result"]["batch_size"] for k in ("learner_b32", "learner_b128")]
    assert batches == [4, 8]
    learn = result["replay_learn"]["result"]["learn"]
    assert learn["updates_per_s"] > 0 and learn["device"] == "cpu"
    assert result["up"]["status"] == "ok"  # pybullet is a dependency: the run finished
    assert result["up"]["result"]["env_steps"] >= 200
    assert result["machine"]["lscpu"][0].startswith("Model name")
    assert result["machine"]["cpu_speed_flags"] == list(cpu_identity().flags)
    assert json.loads(done.stdout.strip().splitlines()[-1])["out"] == str(out)


def test_an_existing_result_is_not_overwritten(tmp_path: Path) -> None:
    out = tmp_path / "check.json"
    out.write_text("{}")
    done = subprocess.run(
        [*GSPL, "--tiny", "--out", str(out)], cwd=REPO, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 2 and "exists; --overwrite replaces it" in done.stderr
    assert out.read_text() == "{}"
