"""``gspl bench gpu-check`` (``make gpu-check``): one short check of a GPU node, one JSON file.

Each step is a ``gspl`` command in its own process session with its own time limit (cut to
what is left of the check's ``BUDGET_S``), so a step that fails or overruns is recorded
(exit code, the tail of its stderr) and the next one still runs; one that overruns gets
SIGTERM (``gspl up`` then stops its cluster), then SIGKILL after ``STOP_GRACE_S``. Full
mode (a GPU node):

- ``learner_b32``, ``learner_b128``: ``gspl bench learner --device cuda`` at widths 1 and
  0.25, fp32 and bf16, batch 32 and 128;
- ``replay_learn``: ``gspl bench replay --learn`` feeding a CUDA learner of the ``gpu``
  preset: replay's batches/s and the learner's updates/s end to end against its bare update;
- ``up``: ``gspl up --preset gpu`` on Λ1 (``run.max_height=1``) until
  ``run.stop_at_success`` 0.9, in a temporary runs folder: its wall time and summary
  (skipped, saying why, where pybullet cannot be imported);
- the machine: ``nvidia-smi`` and ``lscpu`` lines, torch's version and device.

Tiny mode runs the same steps on the CPU at toy sizes (width 0.125, batches of 4 and 8,
1-second windows, the smoke preset for a 200-step run) so that a test covers the script.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from common.hardware import cpu_identity
from services.cluster.processes import free_loopback_endpoint

BUDGET_S = {"full": 480.0, "tiny": 600.0}
"""The most the whole check may take (the full one: 8 minutes)."""
STOP_GRACE_S = 20.0
STDERR_TAIL = 2000


@dataclass(frozen=True)
class Step:
    """One ``gspl`` command of the check and how long it may run."""

    name: str
    argv: tuple[str, ...]
    limit_s: float
    needs_pybullet: bool = False


def steps(tiny: bool, device: str, root: Path) -> list[Step]:
    """The check's commands, full or tiny, on ``device``; the run on a free Zenoh port."""
    up_root = str(root / "runs")
    listen = f"cluster.zenoh_listen={free_loopback_endpoint()}"
    if tiny:
        learner = ("--widths", "0.125", "--precision", "fp32", "--updates", "1")
        return [
            Step(
                "learner_b32",
                ("bench", "learner", "--device", device, *learner, "--batch", "4"),
                120,
            ),
            Step(
                "learner_b128",
                ("bench", "learner", "--device", device, *learner, "--batch", "8"),
                120,
            ),
            Step(
                "replay_learn",
                ("bench", "replay", "--preset", "smoke", "--device", device, "--learn")
                + ("--batch", "8", "--seconds", "1", "--producers", "2")
                + ("--steps-per-s", "100", "--target-batches", "0"),
                180,
            ),
            Step(
                "up",
                ("up", "--run", "gpu-check", "--preset", "smoke", "--actors", "1", "--steps", "200")
                + ("--set", listen, "--no-tui", "--root", up_root),
                240,
                needs_pybullet=True,
            ),
        ]
    learner = ("--widths", "1,0.25", "--precision", "fp32,bf16", "--updates", "20")
    return [
        Step(
            "learner_b32", ("bench", "learner", "--device", device, *learner, "--batch", "32"), 75
        ),
        Step(
            "learner_b128", ("bench", "learner", "--device", device, *learner, "--batch", "128"), 90
        ),
        Step(
            "replay_learn",
            ("bench", "replay", "--preset", "gpu", "--device", device, "--learn")
            + ("--batch", "32", "--seconds", "10", "--target-batches", "300"),
            90,
        ),
        Step(
            "up",
            ("up", "--run", "gpu-check", "--preset", "gpu", "--set", "run.max_height=1")
            + ("--set", "run.stop_at_success=0.9", "--set", "eval.every_env_steps=2500")
            + ("--set", "eval.trials=20", "--set", listen, "--no-tui", "--root", up_root),
            210,
            needs_pybullet=True,
        ),
    ]


def run_step(step: Step, cwd: Path, limit_s: float) -> dict[str, Any]:
    """Run ``step`` for at most ``limit_s``; its exit code, wall time and the JSON object
    its stdout ends with."""
    command = " ".join(["gspl", *step.argv])
    if step.needs_pybullet and importlib.util.find_spec("pybullet") is None:
        return {"status": "skipped", "why": "pybullet is not installed (the actors need it)"}
    if limit_s <= 0:
        return {"status": "skipped", "why": "the check's time budget is spent"}
    argv = [sys.executable, "-m", "services.cli.main", *step.argv]
    began = time.monotonic()
    proc = subprocess.Popen(
        argv,
        cwd=cwd,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        stdout, stderr = proc.communicate(timeout=limit_s)
    except subprocess.TimeoutExpired:
        _stop_session(proc)
        stdout, stderr = proc.communicate()
        return {
            "status": "timeout",
            "limit_s": round(limit_s, 1),
            "command": command,
            "stderr_tail": stderr[-STDERR_TAIL:],
        }
    row: dict[str, Any] = {
        "status": "ok" if proc.returncode == 0 else "failed",
        "exit_code": proc.returncode,
        "wall_s": round(time.monotonic() - began, 1),
        "command": command,
    }
    result = _last_json(stdout)
    if result is not None:
        row["result"] = result
    if proc.returncode != 0:
        row["stderr_tail"] = stderr[-STDERR_TAIL:]
    return row


def _stop_session(proc: subprocess.Popen[str]) -> None:
    """SIGTERM the step's process session (``gspl up`` stops its cluster on it), then
    SIGKILL what is left after ``STOP_GRACE_S``."""
    for sig, wait_s in ((signal.SIGTERM, STOP_GRACE_S), (signal.SIGKILL, None)):
        with contextlib.suppress(ProcessLookupError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(wait_s)
            return
        except subprocess.TimeoutExpired:
            continue


def _last_json(stdout: str) -> Any:
    for line in reversed(stdout.strip().splitlines()):
        try:
            return json.loads(line)
        except ValueError:
            continue
    return None


def machine() -> dict[str, Any]:
    """The node: CPU (lscpu's model name, its speed flags), GPUs (nvidia-smi), torch."""
    cpu = cpu_identity()
    info: dict[str, Any] = {
        "cpu": cpu.describe(),
        "cpu_speed_flags": list(cpu.flags),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "cuda_available": torch.cuda.is_available(),
        "lscpu": [line for line in _command_lines(["lscpu"]) if line.startswith("Model name")],
        "nvidia_smi": _command_lines(
            [
                "nvidia-smi",
                "--query-gpu=name,driver_version,memory.total,clocks.max.sm",
                "--format=csv,noheader",
            ]
        ),
    }
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(0)
    return info


def _command_lines(argv: list[str]) -> list[str]:
    if shutil.which(argv[0]) is None:
        return [f"{argv[0]}: not installed"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=30, check=False)
    return done.stdout.strip().splitlines()


def run_gpu_check(tiny: bool, device: str, cwd: Path) -> dict[str, Any]:
    """Every step of the check, then the node's description, as one JSON-ready dict."""
    began = time.monotonic()
    mode = "tiny" if tiny else "full"
    result: dict[str, Any] = {"mode": mode, "device": device}
    with tempfile.TemporaryDirectory(prefix="gspl-gpu-check-") as tmp:
        for step in steps(tiny, device, Path(tmp)):
            left = BUDGET_S[mode] - (time.monotonic() - began)
            result[step.name] = run_step(step, cwd, min(step.limit_s, left))
    result["machine"] = machine()
    result["wall_s"] = round(time.monotonic() - began, 1)
    result["passed"] = all(
        result[name]["status"] in ("ok", "skipped")
        for name in ("learner_b32", "learner_b128", "replay_learn", "up")
    )
    return result
