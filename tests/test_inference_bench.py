"""`gspl bench inference`: a short matrix prints one JSON object with a figure per cell, and
bad options or a run that cannot use central inference stop it in one line."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import cluster_testing as ct
import pytest
from typer.testing import CliRunner

from services.cli.main import app

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_the_bench_prints_one_json_object_with_a_figure_per_cell() -> None:
    argv = ct.gspl(
        "bench", "inference", "--preset", "smoke", "--widths", "0.125", "--actors", "1",
        "--seconds", "1", "--set", f"cluster.zenoh_listen=tcp/127.0.0.1:{ct.free_port()}",
    )  # fmt: skip
    done = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=110)
    assert done.returncode == 0, done.stderr[-3000:]
    result = json.loads(done.stdout)  # stdout holds the JSON document and nothing else
    assert {"cpu_model", "avx512_bf16", "amx", "cores", "load_average_before"} <= set(result)
    (cell,) = result["cells"]
    assert (cell["width"], cell["actors"]) == (0.125, 1)
    assert cell["local_env_steps_per_s"] > 0 and cell["central_env_steps_per_s"] > 0
    assert cell["central_mean_batch_observations"] == 1.0  # one actor of one simulator


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--actors", "two"], "--actors must be comma-separated integers"),
        (["--widths", "0"], "--widths: expected positive widths"),
        (["--set", "run.method=hdqn"], "cluster.inference: central serves the Q-maps only"),
    ],
)
def test_bad_options_stop_the_bench_in_one_line(args, fragment) -> None:
    result = CliRunner().invoke(app, ["bench", "inference", "--preset", "smoke", *args])
    assert result.exit_code == 2, result.output
    (line,) = result.stderr.strip().splitlines()
    assert fragment in line and "Traceback" not in result.output
