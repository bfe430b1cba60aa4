"""``gspl bench gpu-check`` (``make gpu-check``): one short check of a GPU node, one JSON file.

Each step is a ``gspl`` command in its own process with its own time limit, so a step that
fails or overruns is recorded (exit code, the tail of its stderr) and the next one still
runs. Full mode (a GPU node, at most ``FULL_BUDGET_S`` in all):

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

import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from common.hardware import cpu_identity
from services.cluster.processes import next_free_port

FULL_BUDGET_S = 480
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
    listen = f"cluster.zenoh_listen=tcp/127.0.0.1:{next_free_port(17447, set())}"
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


def run_step(step: Step, cwd: Path) -> dict[str, Any]:
    """Run ``step``; its exit code, wall time and the JSON object its stdout ends with."""
    if step.needs_pybullet and importlib.util.find_spec("pybullet") is None:
        return {"status": "skipped", "why": "pybullet is not installed (the actors need it)"}
    argv = [sys.executable, "-m", "services.cli.main", *step.argv]
    began = time.monotonic()
    try:
        done = subprocess.run(
            argv, cwd=cwd, capture_output=True, text=True, timeout=step.limit_s, check=False
        )
    except subprocess.TimeoutExpired as exc:
        tail = (exc.stderr or b"")[-STDERR_TAIL:]
        return {
            "status": "timeout",
            "limit_s": step.limit_s,
            "stderr_tail": tail.decode(errors="replace") if isinstance(tail, bytes) else tail,
        }
    row: dict[str, Any] = {
        "status": "ok" if done.returncode == 0 else "failed",
        "exit_code": done.returncode,
        "wall_s": round(time.monotonic() - began, 1),
        "command": " ".join(["gspl", *step.argv]),
    }
    result = _last_json(done.stdout)
    if result is not None:
        row["result"] = result
    if done.returncode != 0:
        row["stderr_tail"] = done.stderr[-STDERR_TAIL:]
    return row


def _last_json(stdout: str) -> Any:
    for line in reversed(stdout.strip().splitlines()):
        try:
            return json.loads(line)
        except ValueError:
            continue
    return None


def machine() -> dict[str, Any]:
    """The node: CPU (lscpu's model name, bf16 flags), GPUs (nvidia-smi), torch."""
    info: dict[str, Any] = {
        "cpu": cpu_identity().describe(),
        "cpus": os.cpu_count(),
        "torch": torch.__version__,
        "cuda_available": torch.cuda.is_available(),
        "lscpu": _command_lines(["lscpu"], ("Model name", "Flags")),
        "nvidia_smi": _command_lines(
            [
                "nvidia-smi",
                "--query-gpu=name,driver_version,memory.total,clocks.max.sm",
                "--format=csv,noheader",
            ],
            None,
        ),
    }
    if torch.cuda.is_available():
        info["cuda_device"] = torch.cuda.get_device_name(0)
    return info


def _command_lines(argv: list[str], keep: tuple[str, ...] | None) -> list[str]:
    if shutil.which(argv[0]) is None:
        return [f"{argv[0]}: not installed"]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=30, check=False)
    lines = done.stdout.strip().splitlines()
    if keep is not None:
        lines = [_short_flags(line) for line in lines if line.startswith(keep)]
    return lines


def _short_flags(line: str) -> str:
    """lscpu's flag line cut to the speed flags that matter here."""
    if not line.startswith("Flags"):
        return line
    wanted = ("avx2", "avx512f", "avx512_bf16", "amx_bf16", "amx_tile")
    present = [f for f in wanted if f in line.split()]
    return f"Flags (speed): {' '.join(present) or 'none of ' + ' '.join(wanted)}"


def run_gpu_check(tiny: bool, device: str, cwd: Path) -> dict[str, Any]:
    """Every step of the check, then the node's description, as one JSON-ready dict."""
    began = time.monotonic()
    result: dict[str, Any] = {"mode": "tiny" if tiny else "full", "device": device}
    with tempfile.TemporaryDirectory(prefix="gspl-gpu-check-") as tmp:
        for step in steps(tiny, device, Path(tmp)):
            result[step.name] = run_step(step, cwd)
    result["machine"] = machine()
    result["wall_s"] = round(time.monotonic() - began, 1)
    result["passed"] = all(
        result[name]["status"] in ("ok", "skipped")
        for name in ("learner_b32", "learner_b128", "replay_learn", "up")
    )
    return result
