"""``gspl bench cluster``: the cluster against the same components in one process, at the
run's real samples-per-insert ratio, and the cost of transport alone.

1. In process: ``LocalTrainer`` (actor 0, the replay core and the learner in lock-step,
   what ``gspl train`` runs) for ``seconds`` once its learner has started: env steps/s
   and the measured updates per env step.
2. Cluster: replay, learner and N actors under the ``gspl up`` supervisor in a temporary
   runs folder, on free ports. Once every actor is stepping and the learner updating,
   counters are scraped, then again ``seconds`` later: env steps/s (replay's run count),
   updates per env step, insert rate, sample latency, and the replay replies the learner
   and the actors refused over the whole run (their signatures checked: 0 expected).
3. Actors only: N processes each run ``ActorLoop`` (no Zenoh, no learner) for
   ``seconds``; every finished episode is still encoded, which gives the bytes per
   transition on the wire. Cluster over actors-only is the cost of transport and
   learning on the same cores.

``--spi`` sets ``replay.samples_per_insert`` (0, the default, keeps the configured
ratio: on a small CPU machine the learner's update speed then paces everything).
Sample latency quantiles are interpolated within the learner's histogram buckets over
the window, as Prometheus' ``histogram_quantile`` does; ``sample_latency_count`` says how
many batches they rest on (none gives null).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from common.config import Config
from common.hardware import usable_cores
from common.thread_plan import cluster_plan
from services.cluster.dashboard import labelled, scrape_pages
from services.cluster.processes import LaunchSpec, next_free_port
from services.cluster.supervisor import Supervisor

WARMUP_TIMEOUT_S = 180.0
LATENCY = "gspl_learner_sample_latency_seconds_bucket"


def _local_worker(cfg: Config, actor_id: int, seconds: float, start: Any, results: Any) -> None:
    """One no-transport actor (in a spawned process): (steps, seconds, bytes, transitions)."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # PyBullet prints its build time on stdout: keep the JSON clean
    import torch

    from common.wire import encode
    from services.actor.actor_loop import ActorLoop

    torch.set_num_threads(1)
    loop = ActorLoop(cfg, actor_id)
    loop.step()  # first forward pass and episode start happen outside the window
    start.wait()
    steps = wire_bytes = transitions = 0
    began = time.perf_counter()
    while time.perf_counter() - began < seconds:
        taken, finished = loop.step()
        steps += taken
        for item in finished:
            wire_bytes += len(encode(item.message))
            transitions += item.message.episode.num_steps
    results.put((steps, time.perf_counter() - began, wire_bytes, transitions))
    loop.close()


def run_in_process(cfg: Config, seconds: float, root: Path) -> dict[str, float]:
    """``gspl train``'s loop for ``seconds`` once its learner has started updating."""
    from common.run_dir import RunDir
    from services.local.trainer import LocalTrainer

    devnull = os.open(os.devnull, os.O_WRONLY)
    saved = os.dup(1)
    os.dup2(devnull, 1)  # PyBullet prints its build time on stdout: keep the JSON clean
    try:
        trainer = LocalTrainer(cfg, RunDir("bench-in-process", root))
    finally:
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
    try:
        deadline = time.monotonic() + WARMUP_TIMEOUT_S
        while trainer.learner.updates == 0:
            trainer.round()
            if time.monotonic() > deadline:
                raise TimeoutError("cluster bench: the in-process learner never started")
        steps0, updates0, t0 = trainer.status().env_steps, trainer.learner.updates, time.monotonic()
        while time.monotonic() - t0 < seconds:
            trainer.round()
        elapsed = time.monotonic() - t0
        steps = trainer.status().env_steps - steps0
        updates = trainer.learner.updates - updates0
    finally:
        trainer.close()
    return {
        "env_steps_per_s": steps / elapsed,
        "updates_per_env_step": updates / steps if steps else float("nan"),
    }


def run_local(cfg: Config, actors: int, seconds: float) -> dict[str, float]:
    """The no-transport baseline: total env steps/s of ``actors`` ActorLoop processes."""
    ctx = mp.get_context("spawn")
    start, results = ctx.Barrier(actors + 1), ctx.Queue()
    procs = [
        ctx.Process(target=_local_worker, args=(cfg, i, seconds, start, results))
        for i in range(actors)
    ]
    for proc in procs:
        proc.start()
    try:
        start.wait(WARMUP_TIMEOUT_S)
        rows = [results.get(timeout=seconds + WARMUP_TIMEOUT_S) for _ in procs]
    finally:
        for proc in procs:
            proc.join(10)
            if proc.is_alive():
                proc.kill()
    steps_per_s = sum(steps / elapsed for steps, elapsed, _, _ in rows)
    wire_bytes, transitions = sum(r[2] for r in rows), sum(r[3] for r in rows)
    return {
        "env_steps_per_s": steps_per_s,
        "bytes_per_transition": wire_bytes / transitions if transitions else float("nan"),
    }


def histogram_quantile(q: float, buckets: Sequence[tuple[float, float]]) -> float | None:
    """The ``q`` quantile of a cumulative histogram [(upper bound, count), ...], linearly
    interpolated inside its bucket; None when the histogram is empty."""
    if not 0 <= q <= 1:
        raise ValueError(f"quantile must be in [0, 1], got {q}")
    ordered = sorted(buckets)
    if not ordered or ordered[-1][1] <= 0:
        return None
    rank = q * ordered[-1][1]
    lower, below = 0.0, 0.0
    for bound, count in ordered:
        if count >= rank:
            if bound == float("inf"):
                return lower
            width = count - below
            return lower + (bound - lower) * ((rank - below) / width if width else 1.0)
        lower, below = bound, count
    return lower


def _buckets(page: Mapping[str, float]) -> dict[float, float]:
    return {float(labels["le"]): value for labels, value in labelled(page, LATENCY)}


def _total(pages: Sequence[Mapping[str, float]], name: str) -> float:
    return sum(page.get(name, 0.0) for page in pages)


def _rejected_replies(pages: Mapping[str, Sequence[Mapping[str, float]]]) -> float:
    """Replay replies the learner and the actors refused (every kind and reason): 0 when
    replay alone answers, with signatures that check."""
    return sum(
        value
        for role in ("learner", "actor")
        for page in pages[role]
        for sample, value in page.items()
        if sample.startswith(f"gspl_{role}_replies_rejected_total")
    )


def _cluster_pages(sup: Supervisor) -> dict[str, list[dict[str, float]]]:
    urls: dict[str, list[str]] = {"replay": [], "learner": [], "actor": []}
    for child in sup.children:
        if child.metrics_url:
            urls[child.role].append(child.metrics_url)
    return {role: list(pages) for role, pages in scrape_pages(urls, timeout=2.0).items()}


def _wait_until(sup: Supervisor, ready: Callable[[], bool], timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not ready():
        if time.monotonic() > deadline:
            raise TimeoutError(f"cluster bench: no {what} within {timeout:.0f} s")
        sup.tick()
        time.sleep(0.5)


def run_cluster(
    spec: LaunchSpec, cfg: Config, actors: int, seconds: float, run_path: Path
) -> dict[str, float | None]:
    """Env steps/s, insert rate and sample latency of a real cluster over ``seconds``."""
    first_port = next_free_port(cfg.cluster.metrics_port, set())
    sup = Supervisor(spec, run_path, actors, first_port, cfg.cluster.zenoh_listen, run_path)
    sup.start()
    try:

        def stepping() -> bool:
            pages = _cluster_pages(sup)
            acting = [p for p in pages["actor"] if p.get("gspl_actor_env_steps_total", 0) > 0]
            updating = _total(pages["learner"], "gspl_learner_updates_total")
            return len(acting) == actors and updating > 0

        _wait_until(sup, stepping, WARMUP_TIMEOUT_S, "stepping actors and learner")
        before, t0 = _cluster_pages(sup), time.monotonic()
        while time.monotonic() - t0 < seconds:
            sup.tick()
            time.sleep(min(0.5, max(0.0, seconds - (time.monotonic() - t0))))
        after, elapsed = _cluster_pages(sup), time.monotonic() - t0
    finally:
        sup.stop()

    def rate(role: str, name: str) -> float:
        return (_total(after[role], name) - _total(before[role], name)) / elapsed

    old = _buckets(before["learner"][0]) if before["learner"] else {}
    new = _buckets(after["learner"][0]) if after["learner"] else {}
    window = [(le, count - old.get(le, 0.0)) for le, count in new.items()]
    limited = 'gspl_replay_rate_limited_total{side="insert"}'
    run_steps = rate("replay", "gspl_replay_run_env_steps")
    updates = rate("learner", "gspl_learner_updates_total")
    return {
        "env_steps_per_s": run_steps,
        "updates_per_env_step": updates / run_steps if run_steps else None,
        "replay_inserts_per_s": rate("replay", "gspl_replay_inserts_total"),
        "replay_inserted_steps_per_s": rate("replay", "gspl_replay_inserted_steps_total"),
        "replay_rate_limited_inserts_per_s": rate("replay", limited),
        "learner_updates_per_s": updates,
        "sample_latency_p50_s": histogram_quantile(0.5, window),
        "sample_latency_p99_s": histogram_quantile(0.99, window),
        "sample_latency_count": max((count for _, count in window), default=0.0),
        "replies_rejected": _rejected_replies(after),
    }


def run_cluster_bench(
    cfg: Config, spec: LaunchSpec, actors: int, seconds: float, log: Callable[[str], None]
) -> dict[str, Any]:
    """The three phases and their ratios, as one JSON-ready dict."""
    if actors < 1 or seconds <= 0:
        raise ValueError(f"need --actors >= 1 and --seconds > 0, got {actors} and {seconds}")
    with tempfile.TemporaryDirectory(prefix="gspl-bench-") as tmp:
        root = Path(tmp)
        log(f"in process: gspl train's loop for {seconds:.0f} s")
        in_process = run_in_process(cfg, seconds, root)
        log(f"cluster: replay, learner and {actors} actors for {seconds:.0f} s")
        threads = cluster_plan(usable_cores(), actors, cfg.run.torch_threads)
        spec = LaunchSpec(
            spec.run, spec.preset, spec.config_file, spec.overrides, root, threads=threads
        )
        run_path = root / spec.run
        run_path.mkdir(parents=True)
        cluster = run_cluster(spec, cfg, actors, seconds, run_path)
    log(f"actors only: {actors} actors without transport or learner for {seconds:.0f} s")
    local = run_local(cfg, actors, seconds)
    cluster_sps = cluster.pop("env_steps_per_s") or 0.0
    return {
        "actors": actors,
        "seconds": seconds,
        "samples_per_insert": cfg.replay.samples_per_insert,
        "configured_updates_per_env_step": round(
            cfg.replay.samples_per_insert / cfg.learner.batch_size, 4
        ),
        "cluster_env_steps_per_s": round(cluster_sps, 2),
        "cluster_updates_per_env_step": _round(cluster.pop("updates_per_env_step")),
        "in_process_env_steps_per_s": round(in_process["env_steps_per_s"], 2),
        "in_process_updates_per_env_step": _round(in_process["updates_per_env_step"]),
        "cluster_over_in_process": round(cluster_sps / in_process["env_steps_per_s"], 3),
        "actors_only_env_steps_per_s": round(local["env_steps_per_s"], 2),
        "cluster_over_actors_only": round(cluster_sps / local["env_steps_per_s"], 3),
        "bytes_per_transition": round(local["bytes_per_transition"], 1),
        **{k: _round(v) for k, v in cluster.items()},
        "cpus": os.cpu_count(),
    }


def _round(value: float | None) -> float | None:
    return None if value is None else round(value, 4)
