"""How a run divides the machine's cores, and the OpenMP wait policy of its processes.

``run.torch_threads = 0`` (auto) means: in ``gspl up`` each actor gets 1 torch thread, the
replay service 1, and the learner what remains after the actors and its own evaluation
thread, at least 1. In ``gspl train``, where actor, learner and evaluation take turns in
one process, the learner gets every core, less those other work already keeps busy. A
value above 0 is used as it is. Cores are physical cores
(``common.hardware.usable_cores``).

OpenMP (libgomp, which torch's CPU build ships) spins a waiting thread for about 300,000
iterations before it sleeps. With the cores to itself that is faster; beside other
processes the spinning takes the time they need. So processes that share cores by design
(every process of a cluster) start with ``OPENMP_DEFAULTS`` (waiting threads sleep at
once), and ``gspl train`` does so only when other work competes for its cores; a setting
of the user's own is always kept (``apply_openmp_defaults``). docs/results.md has the
measurements behind both.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping, MutableMapping
from dataclasses import dataclass

from common.hardware import BUSY_LOAD_MARGIN

OPENMP_DEFAULTS: dict[str, str] = {"OMP_WAIT_POLICY": "PASSIVE"}
"""Environment defaults of a process that shares its cores (libgomp reads
``OMP_WAIT_POLICY`` at load: PASSIVE sets its spin count to 0)."""
EVALUATION_THREADS = 1
"""The learner's periodic greedy evaluation: one thread beside the updates."""
THREADS_ENV = "GSPL_TORCH_THREADS"
"""How ``gspl up`` hands a service process its planned torch threads (so that the run's
``config.toml`` keeps ``run.torch_threads`` as it was asked)."""


def apply_openmp_defaults(env: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """Set ``OPENMP_DEFAULTS`` in ``env`` (default ``os.environ``) where not set; returns
    the ones it set. Effective only before torch (and so libgomp) is loaded."""
    target = os.environ if env is None else env
    applied = {}
    for name, value in OPENMP_DEFAULTS.items():
        if name not in target and not (name == "OMP_WAIT_POLICY" and "GOMP_SPINCOUNT" in target):
            target[name] = value
            applied[name] = value
    return applied


@dataclass(frozen=True)
class ThreadPlan:
    """Torch threads per process of one cluster."""

    cores: int
    actors: int
    actor: int
    replay: int
    learner: int

    def busy(self, actors: int | None = None) -> int:
        """Threads the cluster keeps busy with ``actors`` (default: the planned count)."""
        return (self.actors if actors is None else actors) * self.actor + self.replay + self.learner

    def describe(self) -> str:
        """One line for the start of ``gspl up``."""
        return (
            f"{self.cores} cores: learner {self.learner} thread(s), "
            f"{self.actor} per actor, replay {self.replay}"
        )


def cluster_plan(cores: int, actors: int, torch_threads: int) -> ThreadPlan:
    """The threads of a cluster of ``actors`` on ``cores``: ``torch_threads`` for the
    learner when above 0, else what the actors and the evaluation thread leave, at least 1."""
    if cores < 1 or actors < 0 or torch_threads < 0:
        raise ValueError(
            f"need cores >= 1, actors >= 0 and threads >= 0, got {cores}, {actors}, {torch_threads}"
        )
    learner = torch_threads or max(1, cores - actors - EVALUATION_THREADS)
    return ThreadPlan(cores=cores, actors=actors, actor=1, replay=1, learner=learner)


def single_process_threads(cores: int, torch_threads: int, other_load: float = 0.0) -> int:
    """Torch threads of ``gspl train``: ``torch_threads`` when above 0, else every core but
    those the 1-minute load ``other_load`` of other work keeps busy, at least 1."""
    if torch_threads:
        return torch_threads
    busy = math.ceil(other_load - BUSY_LOAD_MARGIN) if other_load > BUSY_LOAD_MARGIN else 0
    return max(1, cores - busy)


def service_threads(
    cores: int, torch_threads: int, learner: bool, environ: Mapping[str, str] | None = None
) -> int:
    """Torch threads of a ``gspl serve`` process: 1 without the learner role; with it,
    ``torch_threads`` when above 0, else the plan ``gspl up`` passed in ``THREADS_ENV``,
    else every core but the evaluation's. ValueError for a bad value."""
    if not learner:
        return 1  # replay and the planner run numpy, not torch's kernels
    if torch_threads > 0:
        return torch_threads
    text = (os.environ if environ is None else environ).get(THREADS_ENV)
    if text is not None:
        if not text.isdigit() or int(text) < 1:
            raise ValueError(f"{THREADS_ENV} must be a whole number >= 1, got {text!r}")
        return int(text)
    return cluster_plan(cores, 0, 0).learner
