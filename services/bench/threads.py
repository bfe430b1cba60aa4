"""Threads and OpenMP wait policy against other work on the same cores.

Each case runs in a fresh interpreter (libgomp reads its environment once, when torch
loads): ``DDQNLearner.update`` at one width, batch size and precision, with ``threads``
torch threads and ``OMP_WAIT_POLICY`` unset (libgomp's default: spin, then sleep) or
``PASSIVE`` (sleep at once), alone or beside ``competitors`` busy processes (a Python
loop each, as an actor's simulator is). A case is timed for ``seconds`` after a warm-up;
cases run one after another, so they do not load each other.

Run as a module (``python -m services.bench.threads WIDTH BATCH PRECISION THREADS
SECONDS``) it is one case's worker and prints its updates/s as JSON.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Sequence
from typing import Any

WAIT_POLICIES = ("default", "PASSIVE")
BUSY_LOOP = "while True: pass"


def _worker(width: float, batch_size: int, precision: str, threads: int, seconds: float) -> None:
    import torch

    from services.bench.learner import bench_setup
    from services.learner.ddqn import DDQNLearner

    torch.set_num_threads(threads)
    _, batch, network, config = bench_setup(width, torch.device("cpu"), precision, batch_size, 0)
    learner = DDQNLearner(network, config)
    learner.update(batch)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds or count < 2:
        learner.update(batch)
        count += 1
    print(json.dumps({"updates_per_s": count / (time.perf_counter() - start)}))


def run_case(
    width: float,
    batch_size: int,
    precision: str,
    threads: int,
    wait_policy: str,
    competitors: int,
    seconds: float,
) -> dict[str, Any]:
    """One case's figures (see the module docstring)."""
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_WAIT_POLICY", "GOMP_SPINCOUNT")}
    if wait_policy != "default":
        env["OMP_WAIT_POLICY"] = wait_policy
    busy = [
        subprocess.Popen([sys.executable, "-c", BUSY_LOOP], stdin=subprocess.DEVNULL)
        for _ in range(competitors)
    ]
    try:
        argv = [sys.executable, "-m", __name__, str(width), str(batch_size), precision]
        done = subprocess.run(
            [*argv, str(threads), str(seconds)],
            env=env,
            capture_output=True,
            text=True,
            check=False,
            timeout=max(120.0, 20 * seconds),
        )
    finally:
        for proc in busy:
            proc.kill()
            proc.wait()
    if done.returncode != 0:
        raise RuntimeError(f"thread bench case failed: {done.stderr.strip()[-500:]}")
    rate = json.loads(done.stdout.strip().splitlines()[-1])["updates_per_s"]
    return {
        "threads": threads,
        "wait_policy": wait_policy,
        "competitors": competitors,
        "updates_per_s": round(rate, 3),
    }


def run_thread_bench(
    width: float = 0.25,
    batch_size: int = 32,
    precision: str = "fp32",
    threads: Sequence[int] = (1, 2),
    competitors: Sequence[int] = (0, 1),
    seconds: float = 8.0,
) -> dict[str, Any]:
    """Every case, and the fastest per number of competitors."""
    if seconds <= 0 or not threads or min(threads) < 1 or min(competitors, default=0) < 0:
        raise ValueError("need seconds > 0, threads >= 1 and competitors >= 0")
    rows = [
        run_case(width, batch_size, precision, n, policy, busy, seconds)
        for busy in competitors
        for n in threads
        for policy in WAIT_POLICIES
    ]
    best = {
        str(busy): max((r for r in rows if r["competitors"] == busy), key=_rate)
        for busy in competitors
    }
    return {
        "bench": "threads",
        "width": width,
        "batch_size": batch_size,
        "precision": precision,
        "seconds": seconds,
        "cases": rows,
        "fastest_by_competitors": best,
    }


def _rate(row: dict[str, Any]) -> float:
    return float(row["updates_per_s"])


if __name__ == "__main__":
    w, b, p, n, s = sys.argv[1:6]
    _worker(float(w), int(b), p, int(n), float(s))
