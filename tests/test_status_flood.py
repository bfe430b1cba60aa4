"""`gspl bench status-flood` briefly on loopback with a real replay process: every query of
a flood of status queries from another peer (at the bench's 2,000 a second) is sent and
answered or refused, replay answers many queries from each status snapshot (its worker,
not Zenoh's callback thread, takes the core lock), and the insert and sample rates keep
their pace. The test bounds the rates at half their pace without the flood, since the
suite's other worker shares the 2 cores; the issue's 80% is measured by the bench command
itself on a quiet machine (docs/results.md)."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import cluster_testing as ct
import pytest

pytestmark = [pytest.mark.timeout(180), pytest.mark.slow]
REPO = Path(__file__).resolve().parents[1]
SECONDS, QUERIES = 3, 6000


def test_a_status_flood_leaves_inserts_and_samples_their_pace() -> None:
    argv = ct.gspl(
        *("bench", "status-flood", "--seconds", str(SECONDS), "--queries", str(QUERIES)),
        *("--set", f"cluster.metrics_port={ct.free_port()}"),
    )
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=150)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert result["inserts_per_s"] > 0 and result["samples_per_s"] > 0, result
    assert result["insert_ratio"] >= 0.5 and result["sample_ratio"] >= 0.5, result
    assert result["status_sent"] == QUERIES, result
    assert result["status_send_seconds"] <= 1.5 * SECONDS, result
    assert result["status_answered"] + result["status_refused"] == QUERIES, result
    assert result["replay_status_answered"] == result["status_answered"], result
    assert 0 < result["replay_status_snapshots"] < result["status_answered"], result
