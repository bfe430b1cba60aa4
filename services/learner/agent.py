"""The learner side of one run, built the same way for both runners.

``build_agent`` makes, in this order: the network after ``torch.manual_seed(run.seed)``,
the resolved precision (``learner.precision = "auto"`` measured here), the network's
weights from ``run.init_from`` on a fresh run (before the learner copies it into its
target), the double-DQN learner, the heightmap augmenter and the run recorder; then it
resumes from the run's ``latest.pt`` when asked. ``gspl train`` (``LocalTrainer``)
and the learner service (``LearnerService``) only supply what differs between them: where
batches come from, where published weights go, and which generators a checkpoint keeps.

One checkpoint layout for both runners: the learner's state, the global RNGs, the
runner's generators by name, and ``extra`` with the weights version, the config, the state
size and the goal sampler's state (``None`` where the runner has none here: the cluster's
actors keep their own). Each checkpoint is ``checkpoints/ckpt-<updates>.pt``, and
``latest.pt`` is then made the same file; the newest ``run.keep_checkpoints`` of them are
kept. ``best.pt`` is the recorder's (``services.learner.best``). The last published
weights version is also kept in the run folder (``weights_version``), so a learner stopped
after its last checkpoint goes on from the last version it published and actors, which
take only newer versions, accept it.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np
import torch

from common.atomic_file import atomic_write
from common.augment import batch_augmenter
from common.batch import TensorBatch
from common.config import Config, config_to_dict
from common.goal_graph import GoalGraph
from common.metrics import LearnerMetrics
from common.network import build_network
from common.run_dir import RunDir
from common.wire import RunStatus, WeightsMessage
from services.learner.best import BestCheckpoint
from services.learner.checkpoint import (
    check_same_model,
    link_checkpoint,
    read_checkpoint,
    restore_checkpoint,
    save_checkpoint,
)
from services.learner.ddqn import DDQNLearner
from services.learner.precision_choice import PrecisionChoice, run_learner_config
from services.learner.run_record import Evaluate, RunRecorder
from services.learner.transfer import init_from_checkpoint

VERSION_FILE = "weights_version"
"""The last published weights version, in the run folder."""

WeightsSink = Callable[[WeightsMessage], None]
"""Where published weights go: the trainer's actor, or the service's signed broadcast."""


class GoalSampler(Protocol):
    """A goal distribution whose state a checkpoint keeps (the actor's ``goals``)."""

    def state(self) -> dict[str, Any]: ...

    def restore(self, state: Mapping[str, Any]) -> None: ...


@dataclass
class Agent:
    """A run's learner, augmenter and recorder, with its publish and checkpoint steps."""

    cfg: Config
    run: RunDir
    graph: GoalGraph
    learner: DDQNLearner
    recorder: RunRecorder
    precision: PrecisionChoice
    sink: WeightsSink
    augment: Callable[[TensorBatch, int], TensorBatch]
    metrics: LearnerMetrics | None = None
    generators: Mapping[str, np.random.Generator] = field(default_factory=dict)
    goal_sampler: GoalSampler | None = None
    version: int = -1
    """Version of the last published weights (-1: none yet)."""

    def learn(self, batch: TensorBatch) -> dict[str, float | int]:
        """One double-DQN update on ``batch`` (augmented here), recorded; every
        ``learner.publish_every_updates`` updates the weights are published."""
        syncs = self.learner.target_syncs
        info = self.learner.update(self.augment(batch, self.learner.updates))
        self.recorder.add_update(info)
        if self.metrics is not None:
            self.metrics.updates.inc()
            self.metrics.loss.set(float(info["loss"]))
            self.metrics.target_syncs.inc(self.learner.target_syncs - syncs)
        if self.learner.updates % self.cfg.learner.publish_every_updates == 0:
            self.publish()
        return info

    def publish(self) -> None:
        """Send the online weights as the next version and record that version."""
        self.version += 1
        message = WeightsMessage.from_state_dict(
            self.learner.online.state_dict(), self.version, self.learner.updates
        )
        text = str(self.version).encode("ascii")
        # on the update thread at every publish: atomic, not fsynced (a machine that loses
        # power loses its actors too, so no later version can be outstanding)
        atomic_write(self.run.path / VERSION_FILE, lambda f: f.write(text), durable=False)
        self.sink(message)
        if self.metrics is not None:
            self.metrics.weights_version.set(self.version)

    def checkpoint(self) -> None:
        """Write ``ckpt-<updates>.pt`` in the one layout of both runners, make ``latest.pt``
        that file and remove all but the newest ``run.keep_checkpoints``."""
        extra = {
            "weights_version": self.version,
            "config": config_to_dict(self.cfg),
            "state_size": self.graph.state_size,
            "goal_sampler": None if self.goal_sampler is None else self.goal_sampler.state(),
        }
        path = self.run.checkpoint_at(self.learner.updates)
        save_checkpoint(path, self.learner, extra, self.generators)
        link_checkpoint(path, self.run.latest_checkpoint)
        for old in self.run.rotated_checkpoints()[: -self.cfg.run.keep_checkpoints]:
            old.unlink(missing_ok=True)
        if self.metrics is not None:
            self.metrics.checkpoints.inc()

    def finish(self, status: Callable[[], RunStatus]) -> dict[str, Any]:
        """Publish the final weights and checkpoint, then write the run's summary
        (``finished.json``, after the final evaluation) with the run totals ``status``
        gives then; returns the summary."""
        self.publish()
        self.checkpoint()
        return self.recorder.finish(status(), self.learner)


class CheckpointClock:
    """Says when ``learner.checkpoint_every_s`` has passed since the last checkpoint."""

    def __init__(self, every_s: float) -> None:
        self.every_s, self.last = every_s, time.monotonic()

    def due(self) -> bool:
        """True (and the clock restarts) once the period has passed."""
        now = time.monotonic()
        if now - self.last < self.every_s:
            return False
        self.last = now
        return True


def build_agent(
    cfg: Config,
    run: RunDir,
    graph: GoalGraph,
    device: torch.device,
    sink: WeightsSink,
    *,
    threads: int,
    evaluate: Evaluate | None,
    resume: bool,
    background: bool,
    metrics: LearnerMetrics | None = None,
    generators: Mapping[str, np.random.Generator] | None = None,
    goal_sampler: GoalSampler | None = None,
    check_network: Callable[[torch.nn.Module], None] | None = None,
) -> Agent:
    """The agent of ``cfg``'s run, resumed from ``latest.pt`` when ``resume``. ``threads``
    is the learner's torch thread count (recorded); ``background`` runs evaluations in a
    thread (the cluster) instead of inline; ``check_network`` may refuse the network before
    the precision is measured. Raises ValueError or FileNotFoundError before any update."""
    torch.manual_seed(cfg.run.seed)
    network = build_network(graph, cfg)
    if check_network is not None:
        check_network(network)
    learner_config, precision = run_learner_config(cfg, network, device)
    init = None
    if cfg.run.init_from and not resume:
        init = init_from_checkpoint(network, cfg.run.init_from, cfg, graph)
    agent = Agent(
        cfg=cfg,
        run=run,
        graph=graph,
        learner=DDQNLearner(network, learner_config, device),
        recorder=RunRecorder(
            cfg,
            run,
            evaluate,
            metrics,
            background=background,
            setup=precision.setup(threads),
            resumed=resume,
            best=BestCheckpoint(run, cfg, graph.state_size),
        ),
        precision=precision,
        sink=sink,
        augment=batch_augmenter(
            cfg.learner.heightmap_augment, cfg.model.heightmap_max_m, cfg.run.seed
        ),
        metrics=metrics,
        generators=dict(generators or {}),
        goal_sampler=goal_sampler,
    )
    _record_setup(agent)
    if resume:
        _resume(agent)
    elif init is not None:
        run.log(init)
    agent.version = max(agent.version, _last_published(run))
    if metrics is not None:
        metrics.updates.inc(agent.learner.updates)
        metrics.target_syncs.inc(agent.learner.target_syncs)
    return agent


def _record_setup(agent: Agent) -> None:
    """The resolved precision, its rates and the threads in the run log and metrics."""
    setup = agent.recorder.setup
    agent.run.log({"event": "precision", **setup})
    if agent.metrics is None:
        return
    choice = agent.precision
    agent.metrics.precision.labels(precision=choice.precision, source=choice.source).set(1)
    for precision, rate in choice.updates_per_s.items():
        agent.metrics.precision_rate.labels(precision=precision).set(rate)
    agent.metrics.threads.set(setup["torch_threads"])


def _resume(agent: Agent) -> None:
    """Restore ``latest.pt`` and log a ``learner_resume`` event with the restored update
    count and weights version."""
    path = agent.run.latest_checkpoint
    if not path.exists():
        raise FileNotFoundError(f"cannot resume: no checkpoint at {path}")
    payload = read_checkpoint(path)
    check_same_model(path, payload["extra"], agent.graph.state_size, agent.cfg.model)
    extra = restore_checkpoint(path, payload, agent.learner, agent.generators)
    agent.version = int(extra.get("weights_version", -1))
    agent.run.log(
        {
            "event": "learner_resume",
            "updates": agent.learner.updates,
            "weights_version": agent.version,
        }
    )
    if agent.goal_sampler is not None and extra.get("goal_sampler"):
        agent.goal_sampler.restore(extra["goal_sampler"])
    fresh = sorted(set(agent.generators) - set(payload["generators"]))
    if fresh or (agent.goal_sampler is not None and not extra.get("goal_sampler")):
        # a checkpoint of the other runner: what it does not hold starts afresh
        agent.run.log(
            {
                "event": "resume_fresh",
                "generators": fresh,
                "goal_sampler": not extra.get("goal_sampler"),
            }
        )


def _last_published(run: RunDir) -> int:
    try:
        return int((run.path / VERSION_FILE).read_text(encoding="ascii"))
    except (FileNotFoundError, ValueError):
        return -1
