"""The update with glibc's default allocation against ``learner.keep_freed_memory``.

The setting is process-wide and cannot be undone, so each side runs in its own fresh
(spawned) worker process with the same seed, network and batch: the plain update with
glibc's defaults, the plain update keeping freed memory, and the update a learner runs by
default (every default ``UpdateOptions``, memory kept). The parent times them
interleaved, one update each in turn, so machine load hits all alike. The workers run
with ``OMP_WAIT_POLICY=PASSIVE``, so an idle worker's OpenMP threads sleep instead of
spinning on the cores the timed one uses (spinning neighbours made the plain side look
1.6 times slower than it is). Each worker also counts its minor page faults per update.
The pipes carry only floats and short strings between this benchmark's own processes.
"""

from __future__ import annotations

import contextlib
import multiprocessing
import os
import resource
import time
from collections.abc import Iterator
from multiprocessing.connection import Connection, wait
from multiprocessing.process import BaseProcess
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


@contextlib.contextmanager
def _environment(**values: str) -> Iterator[None]:
    """``values`` in this process's environment (which spawned workers inherit) inside."""
    saved = {key: os.environ.get(key) for key in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, old in saved.items():
            if old is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = old


def _receive(conn: Connection, worker: BaseProcess) -> Any:
    """The worker's next answer; RuntimeError when it exits or stays silent instead."""
    ready = wait([conn, worker.sentinel], WORKER_TIMEOUT_S)
    if conn in ready:
        return conn.recv()
    if worker.sentinel in ready:
        raise RuntimeError(f"an allocator bench worker exited with code {worker.exitcode}")
    raise RuntimeError(f"an allocator bench worker gave no answer in {WORKER_TIMEOUT_S:.0f} s")


def bench_allocator(
    width: float, updates: int, precision: str, threads: int, batch_size: int = 32, seed: int = 0
) -> dict[str, Any]:
    """Updates/s and minor faults per update of each of ``SIDES`` on CPU, and each one's
    speed-up over the plain update with glibc's defaults (the sides take turns in a
    rotating order, so none always runs right after another)."""
    ctx = multiprocessing.get_context("spawn")
    sides: dict[str, tuple[Connection, BaseProcess]] = {}
    try:
        for name in SIDES:
            parent, child = ctx.Pipe()
            args = (child, name, width, precision, threads, batch_size, seed)
            worker = ctx.Process(target=_worker, args=args, daemon=True)
            with _environment(OMP_WAIT_POLICY="PASSIVE"):
                worker.start()
            child.close()  # the worker holds its end: a dead worker reads as end of file
            sides[name] = (parent, worker)
        for conn, worker in sides.values():
            _receive(conn, worker)
        seconds = dict.fromkeys(sides, 0.0)
        names = list(sides)
        for turn in range(updates):
            for name in names[turn % len(names) :] + names[: turn % len(names)]:
                conn, worker = sides[name]
                conn.send("update")
                seconds[name] += float(_receive(conn, worker))
        faults = {}
        for name, (conn, worker) in sides.items():
            conn.send("stop")
            faults[name] = int(_receive(conn, worker)) // updates
    finally:
        for conn, worker in sides.values():
            conn.close()
            worker.join(timeout=10)
            if worker.is_alive():
                worker.kill()
                worker.join()
    rates = {name: updates / s for name, s in seconds.items()}
    return {
        "width": width,
        "precision": precision,
        "updates_per_s": rates,
        "minor_faults_per_update": faults,
        "speedup_over_plain": {name: rate / rates["plain"] for name, rate in rates.items()},
    }
