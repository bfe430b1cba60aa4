"""Commands that need no network, simulator or transport start quickly: in a fresh
interpreter they run without importing torch, zenoh or pybullet (import tracing, not wall
time: those three are most of a slow start)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from common.config import load_config
from services.experiment.cost import Rates, acting_key, learner_key

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "zenoh", "pybullet")
PROBE = """
import json, sys
from services.cli.main import app
try:
    app(sys.argv[1:], standalone_mode=False)
finally:
    loaded = sorted(m for m in {heavy!r} if m in sys.modules)
    print("LOADED=" + json.dumps(loaded), file=sys.stderr)
"""


def loaded_modules(*args: str) -> list[str]:
    """The heavy modules a fresh interpreter had imported after running ``gspl args``."""
    done = subprocess.run(
        [sys.executable, "-c", PROBE.format(heavy=HEAVY), *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr
    (line,) = [x for x in done.stderr.splitlines() if x.startswith("LOADED=")]
    return json.loads(line.removeprefix("LOADED="))


@pytest.mark.parametrize(
    "args",
    [
        ["--help"],
        ["train", "--help"],
        ["graph", "stats"],
        ["config", "show", "--preset", "cpu"],
    ],
)
def test_light_commands_load_no_torch(args: list[str]) -> None:
    assert loaded_modules(*args) == []


def test_pricing_a_grid_from_a_rates_file_loads_no_torch(tmp_path: Path) -> None:
    grid = tmp_path / "grid.toml"
    grid.write_text(
        'name = "g"\npreset = "smoke"\nmethods = ["ours"]\nmax_heights = [1]\nseeds = [0]\n'
    )
    cfg = load_config("smoke", overrides=["run.name=ours-h1-s0"])
    rates = tmp_path / "rates.json"
    Rates({learner_key(cfg): 2.0}, {acting_key(cfg, "local"): 10.0}).save(rates)
    args = ["experiment", str(grid), "--rates", str(rates), "--dry-run", "--json"]
    assert loaded_modules(*args, "--root", str(tmp_path / "runs")) == []
