"""``gspl bench status-flood``: replay's insert and sample rates without and with a flood of
status queries from another local peer.

A real ``gspl replay`` process on loopback (a temporary runs folder, free ports, its limiter
opened wide so that neither side waits for the other) is driven from this process by two
threads, one inserting synthetic episodes of ``EPISODE_STEPS`` steps and one sampling
batches of ``learner.batch_size``, each sending its next query once the last is answered.
Their rates are counted over ``seconds`` without a flood and ``seconds`` with one, in
``ROUNDS`` alternations (off-on, on-off, ...) so that other work on the machine weighs on
both alike. While the flood is on, a spawned process (one Zenoh peer) sends status queries
at ``queries / seconds`` a second, without waiting for answers; once all ``queries`` are
sent it counts RunStatus replies (answered), ``busy`` refusals (refused), other
refusals, and the queries with no reply within ``REPLY_TIMEOUT_S`` (unanswered). Every
query carries a fresh nonce, and every reply counts only once its signature by replay's
key for that nonce is checked (``signed_replies``; one that fails counts as other).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import re
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from common import wire
from common.bus import Keys, open_session
from common.config import ClusterConfig, Config
from common.goal_graph import default_graph
from common.metrics import scrape
from common.run_secret import RunKeys
from common.signed_replies import ReplyKind, ReplyRejected, new_nonce, open_reply
from common.signing import Verifier
from services.bench.replay_process import START_TIMEOUT_S, ReplayProcess, wait_until
from services.replay.synthetic import synthetic_episode

EPISODE_STEPS = 2
"""Steps of each inserted episode (3 heightmaps: about 26 kB on the wire)."""
EPISODE_POOL = 16
"""Distinct synthetic episodes cycled through (each insert differs in its index)."""
WIDE_OPEN = (
    "replay.samples_per_insert=1e9",
    "cluster.actors=1000000",
    "run.env_steps=1000000000000",
)
"""Overrides that keep replay's limiter and budget out of the way: any sampling is allowed
and the insert slack (two longest episodes per actor) is never used up."""
REPLY_TIMEOUT_S = 10.0
ROUNDS = 5
"""Alternations of the windows without and with the flood."""
BURST_S = 0.005
"""The flood's send period: each burst catches up with an even spread over the window."""
RETRY_S = 0.01
"""Pause of a driver refused for now (``not_ready`` before learning_starts)."""
STATUS_SERIES = "gspl_replay_status_queries_total"
SNAPSHOTS = "gspl_replay_status_snapshots_total"


@dataclass
class Counts:
    """Replies the driver threads have had, by kind."""

    inserted: int = 0
    sampled: int = 0
    refused: int = 0


def _opened(verifier: Verifier, nonce: bytes, reply: zenoh.Reply, kind: ReplyKind) -> Any:
    """The message of a reply replay sealed for ``nonce`` (``kind`` if ok, else a Refusal),
    or None for any other reply."""
    ok = reply.ok is not None
    kind = kind if ok else wire.Refusal
    payload = (reply.ok if ok else reply.err).payload.to_bytes()
    try:
        body = open_reply(verifier, nonce, kind, payload, wire.DEFAULT_MAX_BYTES)
    except ReplyRejected:
        return None
    return wire.decode(body, expect=kind)


def _insert_loop(
    session: zenoh.Session,
    keys: Keys,
    verifier: Verifier,
    heightmap_max_m: float,
    counts: Counts,
    stop: Any,
) -> None:
    rng = np.random.default_rng(0)
    pool = [synthetic_episode(rng, default_graph(), EPISODE_STEPS) for _ in range(EPISODE_POOL)]
    index = 0
    while not stop.is_set():
        episode = pool[index % EPISODE_POOL]
        steps = EPISODE_STEPS * (index + 1)
        message = wire.EpisodeMessage(episode, 0, 0, 0, steps, index, 0.0, heightmap_max_m)
        nonce, payload = new_nonce(), wire.encode(message)
        for reply in session.get(
            keys.episodes, payload=payload, attachment=nonce, timeout=REPLY_TIMEOUT_S
        ):
            answer = _opened(verifier, nonce, reply, wire.InsertReply)
            if isinstance(answer, wire.InsertReply) and answer.status == "stored":
                counts.inserted += 1
            else:
                counts.refused += 1
                stop.wait(RETRY_S)
        index += 1


def _sample_loop(
    session: zenoh.Session,
    keys: Keys,
    verifier: Verifier,
    batch_size: int,
    counts: Counts,
    stop: Any,
) -> None:
    request_id = 0
    while not stop.is_set():
        nonce, payload = new_nonce(), wire.encode(wire.SampleRequest(request_id, batch_size))
        for reply in session.get(
            keys.sample, payload=payload, attachment=nonce, timeout=REPLY_TIMEOUT_S
        ):
            if isinstance(_opened(verifier, nonce, reply, wire.SampleBatch), wire.SampleBatch):
                counts.sampled += 1
            else:
                counts.refused += 1
                stop.wait(RETRY_S)
        request_id += 1


def _flood(
    endpoint: str, run: str, pem: bytes, queries: int, seconds: float, go: Any, results: Any
) -> None:
    """The flooding peer (in a spawned process): while ``go`` is set, a burst every
    ``BURST_S`` keeps the queries sent at ``queries / seconds`` per second of flood time;
    their replies wait in Zenoh's channels until the last is sent, then are checked with
    replay's public key ``pem`` and counted onto ``results`` with the flood time the
    sending took."""
    verifier = Verifier.from_pem(run, pem)
    session = open_session(ClusterConfig(zenoh_listen=endpoint), {"bench"})
    querier = session.declare_querier(Keys(run).replay_status, timeout=REPLY_TIMEOUT_S)
    results.put("ready")
    pending: list[tuple[bytes, Any]] = []
    sent_s, last = 0.0, None
    while len(pending) < queries:
        if not go.is_set():
            go.wait()
            last = None
            continue
        now = time.perf_counter()
        sent_s += 0.0 if last is None else now - last
        last = now
        due = min(queries, int(sent_s / seconds * queries) + 1)
        nonces = [new_nonce() for _ in range(due - len(pending))]
        pending += [(nonce, querier.get(attachment=nonce)) for nonce in nonces]
        time.sleep(BURST_S)
    got = {"answered": 0, "refused": 0, "other": 0}
    for nonce, replies in pending:
        for reply in replies:
            answer = _opened(verifier, nonce, reply, wire.RunStatus)
            if isinstance(answer, wire.RunStatus):
                got["answered"] += 1
            elif isinstance(answer, wire.Refusal) and answer.reason == "busy":
                got["refused"] += 1
            else:
                got["other"] += 1
    results.put({"sent": queries, "send_seconds": sent_s, **got})
    querier.undeclare()
    session.close()


def _window(counts: Counts, seconds: float, into: list[float]) -> None:
    """Add the inserts, sampled batches and seconds of the next ``seconds`` to ``into``."""
    inserted, sampled, began = counts.inserted, counts.sampled, time.monotonic()
    time.sleep(seconds)
    into[0] += counts.inserted - inserted
    into[1] += counts.sampled - sampled
    into[2] += time.monotonic() - began


def _alternate(counts: Counts, seconds: float, go: Any) -> tuple[list[float], list[float]]:
    """[inserts, batches, seconds] without and with the flood, over ``ROUNDS`` rounds of
    both (off-on, then on-off); the flood is left on to send what it has not yet sent."""
    without, flooded = [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]
    part = seconds / ROUNDS
    for round_ in range(ROUNDS):
        for flood in (False, True) if round_ % 2 == 0 else (True, False):
            if flood:
                go.set()
            else:
                go.clear()
            _window(counts, part, flooded if flood else without)
    go.set()
    return without, flooded


def _status_metrics(url: str) -> dict[str, float]:
    page = scrape(url)
    outcome = re.compile(rf'{STATUS_SERIES}{{outcome="(\w+)"}}')
    found = {m[1]: v for k, v in page.items() if (m := outcome.fullmatch(k))}
    return {
        "replay_status_answered": found.get("answered", 0.0),
        "replay_status_refused": found.get("busy", 0.0),
        "replay_status_snapshots": page.get(SNAPSHOTS, 0.0),
    }


def run_status_flood_bench(
    cfg: Config, preset: str, sets: list[str], seconds: float, queries: int
) -> dict[str, Any]:
    """Insert and sample rates without and with the flood, their ratios and its replies."""
    if seconds <= 0 or queries < 1:
        raise ValueError(f"need --seconds > 0 and --queries >= 1, got {seconds} and {queries}")
    run, endpoint = cfg.run.name, cfg.cluster.zenoh_listen
    ctx = mp.get_context("spawn")
    go, results = ctx.Event(), ctx.Queue()
    stop, counts = threading.Event(), Counts()
    with tempfile.TemporaryDirectory(prefix="gspl-bench-") as tmp:
        replay = ReplayProcess(cfg, Path(tmp), sets, preset)
        verifier = RunKeys.load(run, tmp, environ={}).replay_public
        flood = ctx.Process(
            target=_flood,
            args=(endpoint, run, verifier.to_pem(), queries, seconds, go, results),
        )
        session = open_session(ClusterConfig(zenoh_listen=endpoint), {"bench"})
        keys = Keys(run)
        drivers = [
            threading.Thread(
                target=_insert_loop,
                args=(session, keys, verifier, cfg.model.heightmap_max_m, counts, stop),
                daemon=True,
            ),
            threading.Thread(
                target=_sample_loop,
                args=(session, keys, verifier, cfg.learner.batch_size, counts, stop),
                daemon=True,
            ),
        ]
        try:
            flood.start()
            results.get(timeout=START_TIMEOUT_S)
            for thread in drivers:
                thread.start()
            wait_until(lambda: counts.sampled > 0, START_TIMEOUT_S, "sampled batch")
            without, flooded = _alternate(counts, seconds, go)
            sent = results.get(timeout=seconds + 2 * REPLY_TIMEOUT_S)
            replay_side = _status_metrics(replay.url)
        finally:
            stop.set()
            for thread in drivers:
                thread.join(REPLY_TIMEOUT_S)
            session.close()
            flood.join(REPLY_TIMEOUT_S)
            if flood.is_alive():
                flood.kill()
            replay.stop()
    rates = [n / without[2] for n in without[:2]]
    flood_rates = [n / flooded[2] for n in flooded[:2]]
    return {
        "seconds": seconds,
        "rounds": ROUNDS,
        "episode_steps": EPISODE_STEPS,
        "batch_size": cfg.learner.batch_size,
        "inserts_per_s": round(rates[0], 2),
        "samples_per_s": round(rates[1], 2),
        "flood_inserts_per_s": round(flood_rates[0], 2),
        "flood_samples_per_s": round(flood_rates[1], 2),
        "insert_ratio": round(flood_rates[0] / rates[0], 3) if rates[0] else None,
        "sample_ratio": round(flood_rates[1] / rates[1], 3) if rates[1] else None,
        "status_sent": sent["sent"],
        "status_send_seconds": round(sent["send_seconds"], 3),
        "status_answered": sent["answered"],
        "status_refused": sent["refused"],
        "status_other": sent["other"],
        "status_unanswered": sent["sent"] - sent["answered"] - sent["refused"] - sent["other"],
        **replay_side,
        "cpus": os.cpu_count(),
    }
