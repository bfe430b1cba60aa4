"""The single-process trainer: the cluster's own components, wired in one process, in turn.

One agent, two runners (as in Acme): ``gspl up`` runs actors (``ActorLoop``), replay
(``ReplayCore``) and the learner (``DDQNLearner`` + ``RunRecorder``) as processes joined
by Zenoh; ``gspl train`` runs the same parts here, in lock-step, joined by three small
hand-overs:

- the episode sink: every finished episode goes to ``ReplayCore.insert``, whose reply
  (the run's env steps) sets the actor's epsilon, as an insert reply does in the cluster;
- the batch source: ``ReplayCore.sample`` until the samples-per-insert limiter refuses,
  so the update ratio is the configured one, exactly;
- the weights source: every ``publish_every_updates`` updates the actor loads the
  learner's weights as a WeightsMessage, the lag the cluster's actors have.

So actor 0 draws the same goals and layouts in both runners, and the seeding, pacing,
epsilon, metric names, checkpoints and run folder are the cluster's. Batches can also be
drawn by priority (``replay.priority_exponent`` > 0, single process only).
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from common.augment import batch_augmenter
from common.batch import Batch, TensorBatch, batch_to_tensors
from common.config import Config, config_to_dict, dump_toml
from common.goal_graph import GoalGraph
from common.hardware import usable_cores
from common.model import torch_device
from common.network import build_network
from common.run_dir import RunDir
from common.run_graph import run_graph
from common.schedule import LinearSchedule
from common.thread_plan import single_process_threads
from common.wire import EpisodeMessage, RunStatus, WeightsMessage
from services.actor.actor_loop import ActorLoop
from services.learner.checkpoint import check_same_model, load_checkpoint, save_checkpoint
from services.learner.ddqn import DDQNLearner
from services.learner.precision_choice import run_learner_config
from services.learner.run_record import RunRecorder
from services.learner.transfer import init_from_checkpoint
from services.local.evaluation import RunEvaluator
from services.replay.core import Refused, ReplayCore

RESTORE_CHUNK = 256


class LocalTrainer:
    """Actor 0, the replay core and the learner of one run, in one process."""

    def __init__(
        self, cfg: Config, run: RunDir, resume: bool = False, threads: int | None = None
    ) -> None:
        self.threads = threads or single_process_threads(usable_cores(), cfg.run.torch_threads)
        torch.set_num_threads(self.threads)
        np.random.seed(cfg.run.seed % 2**32)
        self.device = torch_device(cfg.run.device)
        self.graph: GoalGraph = run_graph(cfg)
        torch.manual_seed(cfg.run.seed)  # the learner service seeds its network the same way
        network = build_network(self.graph, cfg)
        learner_config, self.precision = run_learner_config(cfg, network, self.device)
        self.cfg, self.run = cfg, run
        init = None
        if cfg.run.init_from and not resume:
            init = init_from_checkpoint(network, cfg.run.init_from, cfg, self.graph)
        self.learner = DDQNLearner(network, learner_config, self.device)
        self.augment = batch_augmenter(
            cfg.learner.heightmap_augment, cfg.model.heightmap_max_m, cfg.run.seed
        )
        self.replay = ReplayCore(cfg, self.graph, run.replay)
        self.actor = ActorLoop(cfg, 0, self.graph)
        self.evaluator = RunEvaluator(cfg, self.graph, run, self.device)
        self.recorder = RunRecorder(
            cfg,
            run,
            self.evaluator,
            background=False,
            setup=self.precision.setup(self.threads),
            resumed=resume,
        )
        self.beta = LinearSchedule(cfg.replay.importance_exponent, 1.0, cfg.run.env_steps)
        self.rngs = {
            "goals": self.actor.goal_rng,
            "policy": self.actor.policy_rng,
            "replay": self.replay.store.rng,
        }
        self.version = -1
        self._pending: deque[EpisodeMessage] = deque()
        run.log({"event": "precision", **self.recorder.setup})
        if resume:
            self._resume()
        elif init is not None:
            run.log(init)
        run.config.write_text(dump_toml(cfg))  # a resume may have changed the budget
        self._publish()

    # -- resume and checkpoints ---------------------------------------------------------------
    def _resume(self) -> None:
        path = self.run.latest_checkpoint
        if not path.exists():
            raise FileNotFoundError(f"cannot resume: no checkpoint at {path}")
        extra = load_checkpoint(path, self.learner, generators=self.rngs)
        check_same_model(path, extra, self.graph.state_size, self.cfg.model)
        self.version = int(extra.get("weights_version", -1))
        if extra.get("goal_sampler"):
            self.actor.goals.restore(extra["goal_sampler"])
        while self.replay.restore_step(RESTORE_CHUNK):
            pass
        stats = self.replay.restore_stats
        self.actor.observe_run_steps(self.replay.totals.env_steps)
        self.run.log({"event": "resume", "replay_episodes": len(self.replay.store), **vars(stats)})

    def checkpoint(self) -> None:
        """Sync replay and write ``latest.pt`` (learner, weights version, RNGs)."""
        self.replay.sync()
        extra = {
            "goal_sampler": self.actor.goals.state(),
            "weights_version": self.version,
            "config": config_to_dict(self.cfg),
            "state_size": self.graph.state_size,
        }
        save_checkpoint(self.run.latest_checkpoint, self.learner, extra, generators=self.rngs)

    # -- the three hand-overs -----------------------------------------------------------------
    def _publish(self) -> None:
        """The weights source: the actor acts with the learner's weights from now on."""
        self.version += 1
        online = self.learner.online.state_dict()
        self.actor.load(WeightsMessage.from_state_dict(online, self.version, self.learner.updates))

    def _insert_pending(self) -> None:
        """The episode sink: insert in order until replay refuses (it then waits)."""
        while self._pending:
            reply = self.replay.insert(self._pending[0])
            self.actor.observe_run_steps(reply.env_steps)
            if reply.status in ("rate_limited", "busy"):
                return
            self._pending.popleft()

    def _learn(self) -> bool:
        """The batch source: update while the limiter allows; True once the run is finished."""
        size = self.cfg.learner.batch_size
        every = self.cfg.learner.publish_every_updates
        while True:
            try:
                info = self._update(size)
            except Refused as refused:
                return refused.reason == "finished"
            self.recorder.add_update(info)
            if self.learner.updates % every == 0:
                self._publish()

    def _tensors(self, batch: Batch) -> TensorBatch:
        tensors = batch_to_tensors(batch, self.device, self.cfg.model.heightmap_max_m)
        return self.augment(tensors, self.learner.updates)

    def _update(self, size: int) -> dict[str, float | int]:
        if self.replay.store.priorities is None:
            batch = self.replay.sample(size)
            return self.learner.update(self._tensors(batch))
        beta = self.beta(self.replay.totals.env_steps)
        sample = self.replay.sample_prioritized(size, beta)
        weights = torch.from_numpy(sample.weights).to(self.device)
        info = self.learner.update(self._tensors(sample.batch), weights)
        self.replay.update_priorities(sample, self.learner.last_td_errors.cpu().numpy())
        return info

    # -- the loop -----------------------------------------------------------------------------
    def train(
        self,
        on_log: Callable[[dict[str, Any]], None] | None = None,
        on_beat: Callable[[RunStatus, int], None] | None = None,
        beat_every_s: float = 30.0,
    ) -> dict[str, Any]:
        """Run until replay has ``run.env_steps`` and their updates are made, or until an
        evaluation reaches ``run.stop_at_success``; then evaluate, checkpoint and write
        ``finished.json``. Returns the run's summary. ``on_log`` gets every metrics record;
        ``on_beat`` gets replay's status and the update count every ``beat_every_s``."""
        last_ckpt = last_beat = time.monotonic()
        while True:
            done, record = self.round()
            if record is not None and on_log is not None:
                on_log(record)
            if done or self.recorder.target_reached is not None:
                break
            if on_beat is not None and time.monotonic() - last_beat >= beat_every_s:
                on_beat(self.status(), self.learner.updates)
                last_beat = time.monotonic()
            if time.monotonic() - last_ckpt >= self.cfg.learner.checkpoint_every_s:
                self.checkpoint()
                last_ckpt = time.monotonic()
        self._publish()
        self.checkpoint()
        summary = self.recorder.finish(self.status(), self.learner)
        if on_log is not None:
            on_log({**summary, "final": True})
        return summary

    def round(self) -> tuple[bool, dict[str, Any] | None]:
        """One action in every simulator, its episodes inserted, the updates they allow and
        the run record's tick: (the run is finished, the metrics record written if any)."""
        _, finished = self.actor.step()
        self._pending.extend(item.message for item in finished)
        self._insert_pending()
        done = self._learn()
        self._insert_pending()
        return done, self.recorder.tick(self.status(), self.learner)

    def status(self) -> RunStatus:
        """Replay's run totals now."""
        return self.replay.status()

    def close(self) -> None:
        """Checkpoint (so learner and replay agree after an interrupt), then close the
        simulators and the replay segment."""
        try:
            self.checkpoint()
        finally:
            self.replay.close()
            self.actor.close()
            self.evaluator.close()
