"""``gspl bench replay``: what one replay process serves while episodes pour in.

A real ``gspl replay`` process on loopback (a temporary runs folder, free ports, its
limiter and budget opened wide so that neither side waits on the other, its store capped
at ``STORE_EPISODES``) is loaded from outside over the real wire:

- **Producers.** ``producers`` synthetic producers (default 32) spread over
  ``PRODUCER_PROCESSES`` spawned processes, one Zenoh session each, send episodes of
  ``episode_steps`` steps (default: the run's longest episode, at most ``EPISODE_STEPS``)
  of rendered block scenes (``services.bench.wire``: the real size,
  shape and compressibility) with the actor's insert protocol (a fresh nonce, the reply
  opened with replay's public key, each producer waiting for its ack), paced together at
  ``steps_per_s`` env steps/s. Before the windows they fill replay to ``PREFILL_STEPS``
  unpaced.
- **Consumer.** This process samples with the learner's own input pipeline
  (``services.learner.fetch.SampleFetcher``: ``in_flight`` requests, checked, decoded and
  on the device), as fast as it can, or paced at a target batches/s.

Each window of ``seconds`` gives: batches/s, transitions/s, the inserts and env steps/s
replay acknowledged, whether the insert rate held (at least ``HOLD`` of the target), the
sample round trip's p50 and p99, the batches' bytes/s and the CPU seconds of each role
(replay's process, the producers' processes, this consumer process). Windows: unpaced
at each batch size; paced at ``target_batches`` (batch 32); with ``ceiling``, a bisection
of the paced rate for the highest batches/s of 32 at which the insert rate still holds.
With ``learn``, the consumer is a DDQN learner of ``cfg``'s width on ``device``: its
updates/s on batches from replay against the bare update on one pre-made batch,
alternating windows.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from contextlib import ExitStack
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from prometheus_client import CollectorRegistry

from common import wire
from common.bus import Keys, open_session
from common.config import ClusterConfig, Config
from common.episode import max_episode_steps
from common.goal_graph import default_graph
from common.hardware import cpu_identity
from common.metrics import LearnerMetrics, scrape
from common.model import QNetwork
from common.run_secret import RunKeys
from common.signed_replies import ReplyRejected, new_nonce, open_reply
from common.signing import Verifier
from services.bench.replay_process import START_TIMEOUT_S, ReplayProcess, wait_until
from services.bench.status_flood import WIDE_OPEN
from services.bench.wire import synthetic_episode
from services.learner.ddqn import DDQNLearner
from services.learner.fetch import IN_FLIGHT, SampleFetcher

PRODUCERS = 32
PRODUCER_PROCESSES = 4
EPISODE_STEPS = 10
"""Steps of each episode, where the run's episodes may be that long (else its longest)."""
STEPS_PER_S = 1000.0
TARGET_BATCHES_PER_S = 300.0
BATCH_SIZES = (32, 128)
POOL_EPISODES = 16
"""Distinct rendered episodes per producer process (each send is a new message)."""
STORE_EPISODES = 4000
PREFILL_STEPS = 2000
HOLD = 0.95
"""Share of a target rate that counts as holding it."""
CEILING_PROBES = 5
INSERT_TIMEOUT_S = 5.0
CLK_TCK = os.sysconf("SC_CLK_TCK")


def _cpu_s(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` so far (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / CLK_TCK


# -- producers (spawned processes) --------------------------------------------------------------
def _producer_process(
    endpoint: str,
    run: str,
    pem: bytes,
    first_id: int,
    producers: int,
    episode_steps: int,
    heightmap_max_m: float,
    gap_s: Any,
    counts: Any,
    stop: Any,
    ready: Any,
) -> None:
    """``producers`` insert threads on one session; each waits ``gap_s.value`` seconds
    between its episodes' starts (0 = unpaced, < 0 = paused) and adds what replay stored
    to ``counts`` (episodes, env steps, other replies)."""
    torch.set_num_threads(1)
    verifier = Verifier.from_pem(run, pem)
    session = open_session(ClusterConfig(zenoh_listen=endpoint), {"bench"})
    keys = Keys(run)
    rng = np.random.default_rng(first_id)
    pool = [synthetic_episode(rng, episode_steps, default_graph()) for _ in range(POOL_EPISODES)]
    done = threading.Event()

    def produce(actor_id: int) -> None:
        due, index = time.monotonic(), 0
        while not done.is_set():
            gap = gap_s.value
            if gap < 0:
                done.wait(0.05)
                due = time.monotonic()
                continue
            if gap > 0:
                due = max(due + gap, time.monotonic() - gap)  # no burst after a stall
                done.wait(max(0.0, due - time.monotonic()))
            episode = pool[(actor_id + index) % POOL_EPISODES]
            steps = episode_steps * (index + 1)
            message = wire.EpisodeMessage(
                episode, actor_id, 0, 0, steps, index, 0.0, heightmap_max_m
            )
            nonce = new_nonce()
            stored = False
            for reply in session.get(
                keys.episodes,
                payload=wire.encode(message),
                attachment=nonce,
                timeout=INSERT_TIMEOUT_S,
            ):
                if reply.ok is None:
                    continue
                try:
                    body = open_reply(
                        verifier, nonce, wire.InsertReply, reply.ok.payload.to_bytes(), 4096
                    )
                    stored = wire.decode(body, 4096, wire.InsertReply).status == "stored"
                except (ReplyRejected, wire.WireError):
                    stored = False
            with counts.get_lock():
                if stored:
                    counts[0] += 1
                    counts[1] += episode.num_steps
                else:
                    counts[2] += 1
            index += 1

    threads = [
        threading.Thread(target=produce, args=(first_id + i,), daemon=True)
        for i in range(producers)
    ]
    for thread in threads:
        thread.start()
    ready.put("ready")
    stop.wait()
    done.set()
    for thread in threads:
        thread.join(INSERT_TIMEOUT_S + 1)
    session.close()


class Producers:
    """The producer processes, their shared pace and counts."""

    def __init__(
        self,
        cfg: Config,
        verifier: Verifier,
        producers: int,
        episode_steps: int,
        processes: int = PRODUCER_PROCESSES,
    ) -> None:
        if producers < 1 or episode_steps < 1:
            raise ValueError(
                f"need --producers >= 1 and --episode-steps >= 1, got {producers} and "
                f"{episode_steps}"
            )
        ctx = mp.get_context("spawn")
        self.producers, self.episode_steps = producers, episode_steps
        self.gap_s = ctx.Value("d", 0.0, lock=False)
        self.counts = ctx.Array("q", 3)
        self.stop_event, ready = ctx.Event(), ctx.Queue()
        shares = [len(part) for part in np.array_split(np.arange(producers), processes)]
        self.procs = []
        first = 0
        for share in (s for s in shares if s):
            self.procs.append(
                ctx.Process(
                    target=_producer_process,
                    args=(
                        cfg.cluster.zenoh_listen,
                        cfg.run.name,
                        verifier.to_pem(),
                        first,
                        share,
                        episode_steps,
                        cfg.model.heightmap_max_m,
                        self.gap_s,
                        self.counts,
                        self.stop_event,
                        ready,
                    ),
                )
            )
            first += share
        for proc in self.procs:
            proc.start()
        try:
            for _ in self.procs:
                ready.get(timeout=START_TIMEOUT_S)
        except queue.Empty:
            self.stop()
            raise TimeoutError(
                f"bench replay: the producers were not ready in {START_TIMEOUT_S:.0f} s"
            ) from None

    def pace(self, steps_per_s: float | None) -> None:
        """Send ``steps_per_s`` env steps/s together; None = as fast as replay answers,
        0 = nothing."""
        if steps_per_s is None:
            self.gap_s.value = 0.0
        elif steps_per_s <= 0:
            self.gap_s.value = -1.0
        else:
            self.gap_s.value = self.producers * self.episode_steps / steps_per_s

    def stored(self) -> tuple[int, int, int]:
        """(episodes, env steps) replay stored so far, and other replies."""
        with self.counts.get_lock():
            return self.counts[0], self.counts[1], self.counts[2]

    def cpu_s(self) -> float:
        """CPU seconds of every producer process so far."""
        return sum(_cpu_s(p.pid) for p in self.procs if p.pid is not None)

    def stop(self) -> None:
        """Stop and join every producer process."""
        self.stop_event.set()
        for proc in self.procs:
            proc.join(INSERT_TIMEOUT_S + 5)
            if proc.is_alive():
                proc.kill()


# -- the consumer -----------------------------------------------------------------------------
class Observed:
    """Round trips and reply bytes the fetcher reported (any fetcher thread)."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latencies: list[float] = []
        self.bytes = 0

    def __call__(self, latency_s: float, nbytes: int) -> None:
        with self.lock:
            self.latencies.append(latency_s)
            self.bytes += nbytes

    def take(self) -> tuple[list[float], int]:
        """What was reported since the last take."""
        with self.lock:
            taken = self.latencies, self.bytes
            self.latencies, self.bytes = [], 0
        return taken


class Load:
    """A running replay, its producers and one consumer's fetcher at one batch size."""

    def __init__(self, replay: ReplayProcess, producers: Producers, target_steps_per_s: float):
        self.replay, self.producers, self.target = replay, producers, target_steps_per_s
        self.observed = Observed()

    def window(
        self,
        fetcher: SampleFetcher,
        seconds: float,
        batches_per_s: float | None = None,
        consume: Callable[[Any], None] = lambda _: None,
    ) -> dict[str, Any]:
        """Take batches for ``seconds`` (paced at ``batches_per_s`` when given), handing
        each to ``consume``; the window's figures."""
        self.observed.take()
        episodes0, steps0, _ = self.producers.stored()
        cpu0 = self._cpu()
        began = time.perf_counter()
        taken = 0
        while (now := time.perf_counter()) - began < seconds:
            if batches_per_s is not None:
                wait = began + taken / batches_per_s - now
                if wait > 0:
                    time.sleep(min(wait, seconds))
                    continue
            batch = fetcher.get(timeout=0.5)
            if batch is not None:
                consume(batch)
                taken += 1
        elapsed = time.perf_counter() - began
        episodes1, steps1, _ = self.producers.stored()
        cpu = {role: round(after - cpu0[role], 2) for role, after in self._cpu().items()}
        latencies, nbytes = self.observed.take()
        env_steps_per_s = (steps1 - steps0) / elapsed
        row: dict[str, Any] = {
            "batch_size": fetcher.batch_size,
            "paced_batches_per_s": batches_per_s,
            "seconds": round(elapsed, 2),
            "batches_per_s": round(taken / elapsed, 1),
            "transitions_per_s": round(taken * fetcher.batch_size / elapsed, 1),
            "inserts_per_s": round((episodes1 - episodes0) / elapsed, 1),
            "env_steps_per_s": round(env_steps_per_s, 1),
            "insert_rate_held": env_steps_per_s >= HOLD * self.target,
            "latency_ms": _quantiles_ms(latencies),
            "bytes_per_s": round(nbytes / elapsed),
            "cpu_s": cpu,
        }
        return row

    def _cpu(self) -> dict[str, float]:
        return {
            "replay": _cpu_s(self.replay.proc.pid),
            "producers": self.producers.cpu_s(),
            "consumer": time.process_time(),
        }


def _quantiles_ms(values: Sequence[float]) -> dict[str, float | None]:
    if not values:
        return {"p50": None, "p99": None}
    ms = np.asarray(values) * 1e3
    return {
        "p50": round(float(np.percentile(ms, 50)), 2),
        "p99": round(float(np.percentile(ms, 99)), 2),
    }


def _fetcher(
    cfg: Config,
    verifier: Verifier,
    batch_size: int,
    in_flight: int,
    device: torch.device,
    observe: Observed,
) -> SampleFetcher:
    graph = default_graph()
    return SampleFetcher(
        Keys(cfg.run.name),
        verifier,
        LearnerMetrics(CollectorRegistry()),
        batch_size=batch_size,
        state_size=graph.state_size,
        meta_actions=0,
        heightmap_max_m=cfg.model.heightmap_max_m,
        max_message_bytes=cfg.cluster.max_message_bytes,
        device=device,
        progress=lambda: (0, ""),
        in_flight=in_flight,
        observe=observe,
    )


def ceiling(load: Load, fetcher: SampleFetcher, seconds: float, top: float) -> dict[str, Any]:
    """Bisect the paced batches/s in (0, ``top``] for the highest rate that replay serves
    (at least ``HOLD`` of it) while the insert rate holds; each probe one window."""
    low, high = 0.0, top
    probes, best = [], None
    for _ in range(CEILING_PROBES):
        rate = (low + high) / 2
        row = load.window(fetcher, seconds, rate)
        probes.append(row)
        if row["insert_rate_held"] and row["batches_per_s"] >= HOLD * rate:
            low, best = rate, row
        else:
            high = rate
    return {
        "batch_size": fetcher.batch_size,
        "batches_per_s": None if best is None else best["batches_per_s"],
        "held_at": None if best is None else best,
        "probes": probes,
    }


def learn_windows(
    cfg: Config,
    load: Load,
    fetcher: SampleFetcher,
    device: torch.device,
    seconds: float,
    rounds: int = 4,
) -> dict[str, Any]:
    """Updates/s of a DDQN learner on batches from replay against the bare update on one
    pre-made batch, in ``rounds`` alternating pairs of windows."""
    graph = default_graph()
    torch.manual_seed(cfg.run.seed)
    network = QNetwork(graph.state_size, cfg.model.width, cfg.model.heightmap_max_m)
    precision = "fp32" if cfg.learner.precision == "auto" else cfg.learner.precision
    learner = DDQNLearner(network, replace(cfg.learner, precision=precision), device)
    premade = None
    while premade is None:
        premade = fetcher.get(timeout=1.0)
    learner.update(premade)
    part = seconds / (2 * rounds)
    bare = full = 0
    bare_s = full_s = 0.0
    rows = []
    for _ in range(rounds):
        began = time.perf_counter()
        while time.perf_counter() - began < part:
            learner.update(premade)
            bare += 1
        bare_s += time.perf_counter() - began
        row = load.window(fetcher, part, consume=learner.update)
        full += round(row["batches_per_s"] * row["seconds"])
        full_s += row["seconds"]
        rows.append(row)
    bare_rate, full_rate = bare / bare_s, full / full_s
    return {
        "device": str(device),
        "width": cfg.model.width,
        "precision": precision,
        "batch_size": fetcher.batch_size,
        "bare_updates_per_s": round(bare_rate, 2),
        "updates_per_s": round(full_rate, 2),
        "full_to_bare_ratio": round(full_rate / bare_rate, 3),
        "windows": rows,
    }


def run_replay_bench(
    cfg: Config,
    preset: str,
    sets: list[str],
    *,
    producers: int = PRODUCERS,
    steps_per_s: float = STEPS_PER_S,
    episode_steps: int = 0,
    batch_sizes: Sequence[int] = BATCH_SIZES,
    seconds: float = 10.0,
    in_flight: int = IN_FLIGHT,
    target_batches: float = TARGET_BATCHES_PER_S,
    find_ceiling: bool = False,
    learn: bool = False,
    device: torch.device | None = None,
    log: Callable[[str], None] = lambda _: None,
) -> dict[str, Any]:
    """The figures of every window, as one JSON-ready dict."""
    if seconds <= 0 or steps_per_s < 0 or in_flight < 1 or not batch_sizes:
        raise ValueError(
            "need --seconds > 0, --steps-per-s >= 0, --in-flight >= 1 and a batch size"
        )
    longest = max_episode_steps(cfg.policy.subgoal_max_steps, cfg.run.max_height)
    episode_steps = episode_steps or min(EPISODE_STEPS, longest)
    if episode_steps > longest:
        raise ValueError(
            f"--episode-steps: an episode of this run has at most {longest} steps, "
            f"got {episode_steps}"
        )
    dev = device or torch.device("cpu")
    sets = [*WIDE_OPEN, f"replay.capacity_episodes={STORE_EPISODES}", *sets]
    result: dict[str, Any] = {
        "cpu": cpu_identity().describe(),
        "cpus": os.cpu_count(),
        "producers": producers,
        "producer_processes": min(producers, PRODUCER_PROCESSES),
        "episode_steps": episode_steps,
        "target_env_steps_per_s": steps_per_s,
        "in_flight": in_flight,
        "window_s": seconds,
    }
    with tempfile.TemporaryDirectory(prefix="gspl-bench-replay-") as tmp, ExitStack() as stack:
        replay = ReplayProcess(cfg, Path(tmp), sets, preset)
        stack.callback(replay.stop)
        verifier = RunKeys.load(cfg.run.name, tmp, environ={}).replay_public
        pool = Producers(cfg, verifier, producers, episode_steps)
        stack.callback(pool.stop)
        load = Load(replay, pool, steps_per_s)
        fetchers: list[SampleFetcher] = []
        session = open_session(ClusterConfig(zenoh_listen=cfg.cluster.zenoh_listen), {"bench"})
        stack.callback(session.close)
        try:
            log(f"bench replay: filling replay to {PREFILL_STEPS} env steps")
            pool.pace(None)
            wait_until(lambda: pool.stored()[1] >= PREFILL_STEPS, START_TIMEOUT_S, "prefill")
            pool.pace(steps_per_s)
            rows = []
            for size in batch_sizes:
                fetcher = _fetcher(cfg, verifier, size, in_flight, dev, load.observed)
                fetchers.append(fetcher)
                fetcher.start(session)
                load.window(fetcher, min(2.0, seconds))  # warm-up
                log(f"bench replay: batch {size}, as fast as replay answers")
                rows.append(load.window(fetcher, seconds))
                if size == 32 and target_batches > 0:
                    log(f"bench replay: batch 32 paced at {target_batches:g}/s")
                    paced = load.window(fetcher, seconds, target_batches)
                    result["target"] = {
                        **paced,
                        "holds": paced["insert_rate_held"]
                        and paced["batches_per_s"] >= HOLD * target_batches,
                    }
                if size == 32 and find_ceiling:
                    top = max(rows[-1]["batches_per_s"] * 1.5, 1.0)
                    log(f"bench replay: the ceiling of batch 32, below {top:.0f}/s")
                    result["ceiling"] = ceiling(load, fetcher, seconds, top)
                if learn and size == batch_sizes[0]:
                    log(f"bench replay: a learner on {dev} against its bare update")
                    result["learn"] = learn_windows(cfg, load, fetcher, dev, 2 * seconds)
                fetcher.stop()
            result["rows"] = rows
            result["replay_metrics"] = _replay_side(replay.url)
        finally:
            for fetcher in fetchers:
                fetcher.stop()
    return result


def _replay_side(url: str) -> dict[str, float]:
    page = scrape(url)
    keys = ("gspl_replay_inserts_total", "gspl_replay_samples_total", "gspl_replay_episodes")
    return {key: page.get(key, 0.0) for key in keys}
