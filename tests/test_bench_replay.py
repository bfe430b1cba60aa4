"""`gspl bench replay`: a real replay process under producers and the learner's fetch path,
in a tiny configuration: every window's figures are there and agree with replay's own counts."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_a_tiny_replay_bench_reports_every_window() -> None:
    argv = [sys.executable, "-m", "services.cli.main", "bench", "replay", "--preset", "smoke"]
    argv += ["--seconds", "1", "--producers", "4", "--batch", "32", "--batch", "64"]
    argv += ["--steps-per-s", "200", "--target-batches", "40", "--ceiling", "--learn"]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=220)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout.strip().splitlines()[-1])
    assert [row["batch_size"] for row in result["rows"]] == [32, 64]
    assert result["episode_steps"] == 5  # the smoke run's longest episode
    for row in [*result["rows"], result["target"], *result["ceiling"]["probes"]]:
        assert row["batches_per_s"] > 0 and row["inserts_per_s"] > 0, row
        assert row["latency_ms"]["p50"] <= row["latency_ms"]["p99"]
        assert row["bytes_per_s"] > 0 and row["cpu_s"]["replay"] > 0
    assert result["target"]["paced_batches_per_s"] == 40
    assert result["target"]["batches_per_s"] <= 40 * 1.05  # paced, not flat out
    assert len(result["ceiling"]["probes"]) == 5
    learn = result["learn"]
    assert learn["updates_per_s"] > 0 and learn["bare_updates_per_s"] > 0
    assert learn["width"] == 0.125 and learn["precision"] == "fp32"
    sampled = sum(
        round(r["batches_per_s"] * r["seconds"]) * r["batch_size"]
        for r in [*result["rows"], result["target"], *result["ceiling"]["probes"]]
    )
    # replay counts every batch it served: those taken in the windows and more
    assert result["replay_metrics"]["gspl_replay_samples_total"] >= sampled
    assert result["replay_metrics"]["gspl_replay_inserts_total"] > 0


def test_a_bad_episode_length_is_refused_before_anything_starts() -> None:
    argv = [sys.executable, "-m", "services.cli.main", "bench", "replay", "--preset", "smoke"]
    argv += ["--episode-steps", "9"]
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "--episode-steps: an episode of this run has at most 5 steps, got 9" in done.stderr
