"""Service roles in one process: replay, learner and planner over one Zenoh session.

With ``cluster.inference = "central"`` the learner's process also runs the inference role
(``services.inference``) on the learner's device: it is told of every publish and declares
its queryable after the learner's first one.

Each process serves one /metrics port, logs one line when ready (``gspl <command> ready:
role=... pid=... metrics=<url> zenoh=<endpoint>``; ``gspl up`` and the tests wait on it)
and stops cleanly when ``stop`` is set: the learner checkpoints, every service undeclares
its keys, the session closes. Setup problems raise ``ServeError`` before any work.
"""

from __future__ import annotations

import logging
import os
import threading
from pathlib import Path

from common.config import Config
from common.logs import announce
from common.run_secret import RunKeys

ROLES = ("replay", "learner", "planner")

log = logging.getLogger(__name__)


class ServeError(Exception):
    """A role cannot start: a bad thread setting, an unreadable run, a busy port."""


def parse_roles(text: str) -> list[str]:
    """Roles from "replay,learner[,planner]" in a fixed start order; raises ValueError."""
    names = [r.strip() for r in text.split(",") if r.strip()]
    unknown = [r for r in names if r not in ROLES]
    if unknown or not names:
        raise ValueError(f"--roles must be a comma list of {', '.join(ROLES)}, got {text!r}")
    return [r for r in ROLES if r in names]


def serve_roles(
    command: str,
    roles: list[str],
    cfg: Config,
    key: RunKeys | None,
    metrics_port: int | None,
    root: Path,
    stop: threading.Event,
) -> None:
    """Run ``roles`` of ``cfg``'s run until ``stop`` is set (or the learner finishes the
    run). ``key``: the run's keys, with the private keys of the learner and replay roles
    among ``roles`` (required with either)."""
    import torch
    import zenoh
    from prometheus_client import CollectorRegistry

    from common.bus import network_exposure, open_session
    from common.config import dump_toml
    from common.hardware import usable_cores
    from common.metrics import (
        InferenceMetrics,
        LearnerMetrics,
        PlannerMetrics,
        ReplayMetrics,
        start_metrics_server,
    )
    from common.model import torch_device
    from common.run_dir import RunDir
    from common.run_graph import run_graph
    from common.thread_plan import service_threads
    from services.evaluation.greedy import RunEvaluator
    from services.inference.service import InferenceService
    from services.learner.service import LearnerService
    from services.planner.search import Planner
    from services.planner.service import PlannerService
    from services.replay.service import ReplayService

    if ("learner" in roles or "replay" in roles) and key is None:
        raise ServeError("the learner and replay roles need the run's keys")
    try:
        threads = service_threads(usable_cores(), cfg.run.torch_threads, "learner" in roles)
    except ValueError as e:
        raise ServeError(str(e)) from None
    torch.set_num_threads(threads)
    registry = CollectorRegistry()
    graph = run_graph(cfg)
    run_dir = RunDir(cfg.run.name, root)
    if "replay" in roles or "learner" in roles:
        run_dir.config.write_text(dump_toml(cfg))
    replay: ReplayService | None = None
    learner: LearnerService | None = None
    inference: InferenceService | None = None
    try:
        if "replay" in roles:
            replay = ReplayService(cfg, run_dir, graph, ReplayMetrics(registry), key=key)
        if key is not None and "learner" in roles:
            device = torch_device(cfg.run.device)
            evaluate = RunEvaluator(cfg, graph, run_dir, torch.device("cpu"))
            learner = LearnerService(
                cfg, run_dir, graph, LearnerMetrics(registry), device, evaluate, key=key
            )
            if cfg.cluster.inference == "central":
                metrics = InferenceMetrics(registry)
                signer, incarnation = learner.signer, learner.incarnation
                inference = InferenceService(cfg, graph, signer, metrics, device, incarnation)
                learner.publish_listeners.append(inference.offer)
    except (ValueError, OSError) as e:
        for built in (replay, learner, inference):
            if built is not None:
                built.close()
        raise ServeError(str(e)) from None
    planner = (
        PlannerService(cfg.run.name, Planner(graph), PlannerMetrics(registry))
        if "planner" in roles
        else None
    )
    first_port = cfg.cluster.metrics_port if metrics_port is None else metrics_port
    endpoint = cfg.cluster.zenoh_router or cfg.cluster.zenoh_listen
    try:
        _, url = start_metrics_server(first_port, registry)
        session = open_session(cfg.cluster, set(roles))
    except (OSError, ValueError, zenoh.ZError) as e:
        for built in (replay, learner, inference):
            if built is not None:
                built.close()
        raise ServeError(
            f"cannot start serving (metrics from port {first_port}, zenoh {endpoint}): {e}"
        ) from None
    started = [s for s in (replay, planner, learner, inference) if s is not None]
    try:
        for service in started:
            service.start(session)
        announce(
            "gspl %s ready: role=%s pid=%d metrics=%s zenoh=%s",
            command, ",".join(roles), os.getpid(), url, endpoint,
        )  # fmt: skip
        if warning := network_exposure(cfg.cluster, set(roles)):
            log.warning("gspl %s: %s", command, warning)
        if learner is not None and learner.run(stop):
            announce("gspl %s finished: the run's summary is in %s", command, run_dir.finished)
        elif learner is None:
            while not stop.wait(0.5):
                pass
    finally:
        for service in reversed(started):
            service.close()
        session.close()
    announce("gspl %s stopped: role=%s pid=%d", command, ",".join(roles), os.getpid())
