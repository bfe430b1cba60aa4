"""A short calibration on this machine: the rates a grid's cost is computed at.

Learner updates/s come from the learner benchmark (``services.bench.learner``: a full
update, replay sampling and tensor conversion included) for each distinct (width,
precision, batch size, device) of the grid. Acting env steps/s come from the training's
own acting code, ``ActorLoop.step`` (simulators, planner, batched policy forward pass),
for each distinct acting key, run with the torch threads the runner gives it. Torch, the
simulator and the benchmark are loaded only when a rate is missing, so a grid priced from
a rates file starts at once.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager

from common.config import Config
from common.hardware import usable_cores
from common.precision import PRECISIONS
from common.thread_plan import cluster_plan, single_process_threads
from services.experiment.cost import Rates, acting_threads
from services.experiment.grid import Experiment


@contextmanager
def torch_threads(threads: int) -> Iterator[None]:
    """Run with ``threads`` torch threads (0 = leave as is), then restore the count."""
    import torch

    before = torch.get_num_threads()
    if threads > 0:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def learner_threads(cfg: Config, runner: str) -> int:
    """The torch threads the runner gives ``cfg``'s learner (``common.thread_plan``)."""
    cores = usable_cores()
    if runner == "cluster":
        return cluster_plan(cores, cfg.cluster.actors, cfg.run.torch_threads).learner
    return single_process_threads(cores, cfg.run.torch_threads)


def learner_rate(cfg: Config, updates: int, threads: int = 0) -> float:
    """Updates/s of ``cfg``'s learner at ``threads`` torch threads (0: as they are), timed
    over ``updates`` full updates (for ``auto``, the faster precision's, which is what
    ``auto`` resolves to)."""
    from common.model import torch_device
    from services.bench.learner import bench_width

    asked = cfg.learner.precision
    precisions = PRECISIONS if asked == "auto" else (asked,)
    with torch_threads(threads):
        rates = [
            bench_width(
                cfg.model.width,
                updates,
                torch_device(cfg.run.device),
                cfg.learner.batch_size,
                precision=p,
            )["updates_per_s"]
            for p in precisions
        ]
    return float(max(rates))


def acting_rate(cfg: Config, threads: int, steps: int) -> float:
    """Env steps/s of actor 0 of ``cfg`` over at least ``steps`` env steps, after one
    warm-up round (resets and the first forward pass)."""
    from services.actor.actor_loop import ActorLoop

    with torch_threads(threads):
        loop = ActorLoop(cfg, 0)
        try:
            loop.step()
            taken, start = 0, time.perf_counter()
            while taken < steps:
                taken += loop.step()[0]
            return taken / (time.perf_counter() - start)
        finally:
            loop.close()


def calibrate(
    experiment: Experiment,
    known: Rates,
    updates: int,
    steps: int,
    log: Callable[[str], None] = lambda _: None,
) -> Rates:
    """``known`` with the rates the grid lacks measured now."""
    if updates < 1 or steps < 1:
        raise ValueError(f"calibration needs >= 1 update and step, got {updates}, {steps}")
    learner, acting = known.missing(experiment)
    rates = Rates(dict(known.updates_per_s), dict(known.env_steps_per_s))
    load, cores = os.getloadavg()[0], usable_cores()
    if (learner or acting) and load > cores / 2:
        log(
            f"warning: load average {load:.1f} on {cores} cores: other work shares the "
            "machine, so the rates measured now are lower than a quiet machine's"
        )
    for key, cfg in learner.items():
        log(f"calibrating the learner ({key}): {updates} updates")
        threads = learner_threads(cfg, experiment.runner)
        rates.updates_per_s[key] = learner_rate(cfg, updates, threads)
    for key, cfg in acting.items():
        log(f"calibrating acting ({key}): {steps} env steps")
        rates.env_steps_per_s[key] = acting_rate(cfg, acting_threads(cfg, experiment.runner), steps)
    return rates
