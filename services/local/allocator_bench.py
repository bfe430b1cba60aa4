"""The update with glibc's default allocation against ``learner.keep_freed_memory``.

The setting is process-wide and cannot be undone, so each side runs in its own fresh
(spawned) worker process with the same seed, network and batch: the plain update with
glibc's defaults, and the plain update keeping freed memory. The sides run one at a time,
each alone on the cores, in two rounds of opposite order (A B, then B A) so slow drift in
the machine's load hits both alike. (Workers alive side by side, taking turns per update,
disturbed each other: the plain side measured anywhere from 1.1 to 2 times slower.) Each
worker also counts its minor page faults per update. The pipes carry only floats and
short strings between this benchmark's own processes.
"""

from __future__ import annotations

import multiprocessing
import resource
import time
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
from typing import Any

import torch

from common.config import LearnerConfig
from common.goal_graph import default_graph
from common.model import QNetwork
from services.learner.ddqn import PLAIN, DDQNLearner
from services.local.bench_batches import BENCH_HEIGHTMAP_MAX_M, filled_store, sampled_batch

WORKER_TIMEOUT_S = 600.0
ROUNDS = 2


SIDES: dict[str, bool] = {"plain": False, "plain+keep_freed_memory": True}
"""Each side's keep_freed_memory."""


def _worker(
    conn: Connection,
    side: str,
    width: float,
    precision: str,
    threads: int,
    batch_size: int,
    seed: int,
) -> None:
    if threads:
        torch.set_num_threads(threads)
    graph = default_graph()
    store = filled_store(graph, seed)
    premade = sampled_batch(store, batch_size, torch.device("cpu"))
    config = LearnerConfig(gamma=1.0, precision=precision, keep_freed_memory=SIDES[side])
    network = QNetwork(graph.state_size, width, BENCH_HEIGHTMAP_MAX_M)
    learner = DDQNLearner(network, config, options=PLAIN)
    learner.update(premade)  # warm-up
    conn.send("ready")
    faults = 0
    while conn.recv() == "update":
        before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        start = time.perf_counter()
        learner.update(premade)
        took = time.perf_counter() - start
        faults += resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
        conn.send(took)
    conn.send(faults)


def _receive(conn: Connection, worker: BaseProcess) -> Any:
    """The worker's next answer; RuntimeError when it exits or stays silent instead."""
    ready = wait([conn, worker.sentinel], WORKER_TIMEOUT_S)
    if conn in ready:
        return conn.recv()
    if worker.sentinel in ready:
        raise RuntimeError(f"an allocator bench worker exited with code {worker.exitcode}")
    raise RuntimeError(f"an allocator bench worker gave no answer in {WORKER_TIMEOUT_S:.0f} s")


def _run_side(
    ctx: multiprocessing.context.SpawnContext,
    side: str,
    updates: int,
    width: float,
    precision: str,
    threads: int,
    batch_size: int,
    seed: int,
) -> tuple[float, int]:
    """(seconds, minor faults) of ``updates`` timed updates in a fresh worker for ``side``."""
    parent, child = ctx.Pipe()
    args = (child, side, width, precision, threads, batch_size, seed)
    worker = ctx.Process(target=_worker, args=args, daemon=True)
    worker.start()
    child.close()  # the worker holds its end: a dead worker reads as end of file
    try:
        _receive(parent, worker)
        seconds = 0.0
        for _ in range(updates):
            parent.send("update")
            seconds += float(_receive(parent, worker))
        parent.send("stop")
        return seconds, int(_receive(parent, worker))
    finally:
        parent.close()
        worker.join(timeout=10)
        if worker.is_alive():
            worker.kill()
            worker.join()


def bench_allocator(
    width: float, updates: int, precision: str, threads: int, batch_size: int = 32, seed: int = 0
) -> dict[str, Any]:
    """Updates/s and minor faults per update of each of ``SIDES`` on CPU over ``ROUNDS``
    rounds of ``updates`` each, and each one's speed-up over the plain update with glibc's
    defaults."""
    ctx = multiprocessing.get_context("spawn")
    names = list(SIDES)
    seconds, faults = dict.fromkeys(names, 0.0), dict.fromkeys(names, 0)
    for turn in range(ROUNDS):
        for name in names if turn % 2 == 0 else names[::-1]:
            took, faulted = _run_side(
                ctx, name, updates, width, precision, threads, batch_size, seed
            )
            seconds[name] += took
            faults[name] += faulted
    rates = {name: ROUNDS * updates / s for name, s in seconds.items()}
    return {
        "width": width,
        "precision": precision,
        "updates_per_s": rates,
        "minor_faults_per_update": {n: f // (ROUNDS * updates) for n, f in faults.items()},
        "speedup_over_plain": {name: rate / rates["plain"] for name, rate in rates.items()},
    }
