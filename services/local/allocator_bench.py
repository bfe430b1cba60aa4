"""The update with glibc's default allocation against ``learner.keep_freed_memory``.

The setting is process-wide and cannot be undone, so each side runs in its own fresh
(spawned) worker process with the same seed, network and batch: the plain update with
glibc's defaults, the plain update keeping freed memory, and the update a learner runs by
default (every default ``UpdateOptions``, memory kept). The parent times them interleaved,
one update each in turn, so machine load hits all alike. Each worker also counts its
minor page faults per update. The pipes carry only floats and short strings between this
benchmark's own processes.
"""

from __future__ import annotations

import multiprocessing
import resource
import time
from multiprocessing.connection import Connection
from typing import Any

import torch

from common.config import LearnerConfig
from common.goal_graph import default_graph
from common.model import QNetwork
from services.learner.ddqn import PLAIN, DDQNLearner, UpdateOptions
from services.local.bench_batches import BENCH_HEIGHTMAP_MAX_M, filled_store, sampled_batch

WORKER_TIMEOUT_S = 600.0


SIDES: dict[str, tuple[bool, UpdateOptions]] = {
    "plain": (False, PLAIN),
    "plain+keep_freed_memory": (True, PLAIN),
    "default": (True, UpdateOptions()),
}
"""Each side's (keep_freed_memory, update options)."""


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
    keep, options = SIDES[side]
    config = LearnerConfig(gamma=1.0, precision=precision, keep_freed_memory=keep)
    network = QNetwork(graph.state_size, width, BENCH_HEIGHTMAP_MAX_M)
    learner = DDQNLearner(network, config, options=options)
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


def _receive(conn: Connection) -> Any:
    if not conn.poll(WORKER_TIMEOUT_S):
        raise RuntimeError(f"an allocator bench worker gave no answer in {WORKER_TIMEOUT_S:.0f} s")
    return conn.recv()


def bench_allocator(
    width: float, updates: int, precision: str, threads: int, batch_size: int = 32, seed: int = 0
) -> dict[str, Any]:
    """Updates/s and minor faults per update of each of ``SIDES`` on CPU, and each one's
    speed-up over the plain update with glibc's defaults."""
    ctx = multiprocessing.get_context("spawn")
    conns: dict[str, Connection] = {}
    workers = []
    try:
        for name in SIDES:
            parent, child = ctx.Pipe()
            args = (child, name, width, precision, threads, batch_size, seed)
            worker = ctx.Process(target=_worker, args=args, daemon=True)
            worker.start()
            workers.append(worker)
            conns[name] = parent
        for conn in conns.values():
            _receive(conn)
        seconds = dict.fromkeys(conns, 0.0)
        for _ in range(updates):
            for name, conn in conns.items():
                conn.send("update")
                seconds[name] += float(_receive(conn))
        faults = {}
        for name, conn in conns.items():
            conn.send("stop")
            faults[name] = int(_receive(conn)) // updates
    finally:
        for worker in workers:
            worker.join(timeout=10)
            if worker.is_alive():
                worker.kill()
    rates = {name: updates / s for name, s in seconds.items()}
    return {
        "width": width,
        "precision": precision,
        "updates_per_s": rates,
        "minor_faults_per_update": faults,
        "speedup_over_plain": {name: rate / rates["plain"] for name, rate in rates.items()},
    }
