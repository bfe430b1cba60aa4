"""``gspl bench inference``: actor env steps/s with local inference (each actor runs its own
network) against central inference (one inference role answers every actor), per network
width and actor count, on this machine.

For each actor count, that many actor processes start once (spawned, one torch thread
each, as ``gspl up`` gives actors) and run every cell in turn: for each width, first local
then central, each builds an ``ActorLoop`` of the run's preset at that width (central: over
``CentralActions``), takes one step outside the window (the first forward pass; for central,
the first answer), then steps for ``seconds``; the cell's figure is the sum of the actors'
env steps/s. The inference role runs in this (the parent) process, on a Zenoh session the
actors connect to, with the torch threads ``gspl up``'s plan gives the learner
(``cluster_plan``), on random weights published as version 0. Unlike a run, nothing else
loads the role's process: there is no learner training beside it, no replay and no episodes
sent. Every actor acts at epsilon 1 (the run's first steps): a random pixel with
probability ``policy.random_pixel_prob``, the network for the rest.

The result holds the CPU model and its bf16 flags, the load average before and after, and
per cell the mean observations per forward pass of the inference role.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from common.config import Config, validate
from common.hardware import cpu_identity, load_average, usable_cores
from common.thread_plan import cluster_plan

if TYPE_CHECKING:
    import zenoh

    from common.signing import Signer

WARMUP_TIMEOUT_S = 300.0
"""How long a cell may take to build its loops and take their first step."""
MODES = ("local", "central")


def cell_config(cfg: Config, width: float, mode: str) -> Config:
    """``cfg`` at network width ``width`` with inference ``mode``."""
    return replace(
        cfg, model=replace(cfg.model, width=width), cluster=replace(cfg.cluster, inference=mode)
    )


def _worker(actor_id: int, learner_pem: bytes, commands: Any, start: Any, results: Any) -> None:
    """One actor process: runs each cell ``commands`` gives (a Config and seconds; None
    ends), reporting (env steps, seconds) per cell."""
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)  # PyBullet prints its build time on stdout: keep the JSON clean
    import torch
    from prometheus_client import CollectorRegistry

    from common.bus import Keys, open_session
    from common.metrics import ActorMetrics
    from common.signing import Verifier
    from services.actor.actor_loop import ActorLoop
    from services.actor.inference_client import CentralActions

    torch.set_num_threads(1)
    session = None
    try:
        while (command := commands.get()) is not None:
            cfg, seconds = command
            actions = None
            if cfg.cluster.inference == "central":
                session = session or open_session(cfg.cluster, {"actor"})
                key = Verifier.from_pem(cfg.run.name, learner_pem)
                metrics = ActorMetrics(CollectorRegistry())
                keys = Keys(cfg.run.name)
                actions = CentralActions(session, keys, key, metrics, threading.Event())
            loop = ActorLoop(cfg, actor_id, actions=actions)
            try:
                loop.step()
                start.wait(WARMUP_TIMEOUT_S)
                steps, began = 0, time.perf_counter()
                while time.perf_counter() - began < seconds:
                    steps += loop.step()[0]
                results.put((steps, time.perf_counter() - began))
            finally:
                loop.close()
    finally:
        if session is not None:
            session.close()


class _Actors:
    """``count`` actor processes that run cells on command."""

    def __init__(self, count: int, learner_pem: bytes) -> None:
        ctx = mp.get_context("spawn")
        self.start, self.results = ctx.Barrier(count + 1), ctx.Queue()
        self.commands = [ctx.Queue() for _ in range(count)]
        self.procs = [
            ctx.Process(target=_worker, args=(i, learner_pem, q, self.start, self.results))
            for i, q in enumerate(self.commands)
        ]
        for proc in self.procs:
            proc.start()

    def run(self, cfg: Config, seconds: float) -> float:
        """Total env steps/s of every actor over ``seconds`` of ``cfg``."""
        for q in self.commands:
            q.put((cfg, seconds))
        self.start.wait(WARMUP_TIMEOUT_S)
        rows = [self.results.get(timeout=seconds + WARMUP_TIMEOUT_S) for _ in self.procs]
        return sum(steps / elapsed for steps, elapsed in rows)

    def close(self) -> None:
        for q in self.commands:
            q.put(None)
        for proc in self.procs:
            proc.join(30)
            if proc.is_alive():
                proc.kill()


def _central_cell(
    cfg: Config, actors: _Actors, seconds: float, session: zenoh.Session, signer: Signer
) -> tuple[float, float | None]:
    """(env steps/s, mean observations per forward pass) of a central cell."""
    import torch
    from prometheus_client import CollectorRegistry

    from common.metrics import InferenceMetrics
    from common.network import build_network
    from common.run_graph import run_graph
    from common.signed_weights import new_incarnation
    from common.wire import WeightsMessage
    from services.inference.service import InferenceService

    graph, registry = run_graph(cfg), CollectorRegistry()
    metrics = InferenceMetrics(registry)
    service = InferenceService(cfg, graph, signer, metrics, torch.device("cpu"), new_incarnation())
    service.offer(WeightsMessage.from_state_dict(build_network(graph, cfg).state_dict(), 0, 0))
    service.start(session)
    try:
        rate = actors.run(cfg, seconds)
    finally:
        service.close()
    passes = registry.get_sample_value("gspl_inference_batch_observations_count") or 0.0
    observations = registry.get_sample_value("gspl_inference_batch_observations_sum") or 0.0
    return rate, (observations / passes if passes else None)


def run_inference_bench(
    cfg: Config,
    widths: Sequence[float],
    actor_counts: Sequence[int],
    seconds: float,
    log: Callable[[str], None],
) -> dict[str, Any]:
    """Every (width, actors) cell, local against central, as one JSON-ready dict."""
    import torch

    from common.bus import open_session
    from common.run_secret import RunKeys

    if not widths or not actor_counts or seconds <= 0 or min(actor_counts) < 1:
        raise ValueError("need widths, actor counts >= 1 and --seconds > 0")
    for width in widths:
        validate(cell_config(cfg, width, "central"))  # ConfigError (a ValueError) names a key
    identity, cores, load_before = cpu_identity(), usable_cores(), load_average()
    keys = RunKeys.generate(cfg.run.name)
    signer = keys.signer("learner")
    pem = keys.learner_public.to_pem()
    # the role's process, listening on the seed endpoint as replay's does in a run
    session = open_session(cfg.cluster, {"learner", "replay"})
    cells: list[dict[str, Any]] = []
    try:
        for count in actor_counts:
            torch.set_num_threads(cluster_plan(cores, count, cfg.run.torch_threads).learner)
            actors = _Actors(count, pem)
            try:
                for width in widths:
                    log(f"{count} actors, width {width:g}: local then central, {seconds:g} s each")
                    local = actors.run(cell_config(cfg, width, "local"), seconds)
                    central, batch = _central_cell(
                        cell_config(cfg, width, "central"), actors, seconds, session, signer
                    )
                    cells.append(
                        {
                            "width": width,
                            "actors": count,
                            "local_env_steps_per_s": round(local, 2),
                            "central_env_steps_per_s": round(central, 2),
                            "central_over_local": round(central / local, 3) if local else None,
                            "central_mean_batch_observations": None
                            if batch is None
                            else round(batch, 2),
                        }
                    )
            finally:
                actors.close()
    finally:
        session.close()
    return {
        "cpu_model": identity.model_name,
        "avx512_bf16": "avx512_bf16" in identity.flags,
        "amx": any(f.startswith("amx") for f in identity.flags),
        "cores": cores,
        "load_average_before": round(load_before, 2),
        "load_average_after": round(load_average(), 2),
        "num_envs": cfg.env.num_envs,
        "seconds": seconds,
        "inference_max_batch": cfg.cluster.inference_max_batch,
        "inference_wait_ms": cfg.cluster.inference_wait_ms,
        "cells": cells,
    }
