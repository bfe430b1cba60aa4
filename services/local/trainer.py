"""The single-process trainer: the cluster's own components, wired in one process, in turn.

One agent, two runners (as in Acme): ``gspl up`` runs actors (``ActorLoop``), replay
(``ReplayCore``) and the learner (``services.learner.agent``) as processes joined by Zenoh;
``gspl train`` runs the same parts here, in lock-step, joined by three small hand-overs:

- the episode sink: every finished episode goes to ``ReplayCore.insert``, whose reply
  (the run's env steps) sets the actor's epsilon, as an insert reply does in the cluster;
- the batch source: ``ReplayCore.sample`` until the samples-per-insert limiter refuses,
  so the update ratio is the configured one, exactly;
- the weights sink: every ``publish_every_updates`` updates the actor loads the
  learner's weights as a WeightsMessage, the lag the cluster's actors have.

So actor 0 draws the same goals and layouts in both runners, and the seeding, pacing,
epsilon, metric names, checkpoints and run folder are the cluster's.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from contextlib import ExitStack
from typing import Any

import numpy as np
import torch

from common.batch import batch_to_tensors
from common.config import Config, dump_toml
from common.goal_graph import GoalGraph
from common.hardware import usable_cores
from common.model import torch_device
from common.run_dir import RunDir
from common.run_graph import run_graph
from common.signed_weights import new_incarnation
from common.thread_plan import single_process_threads
from common.wire import EpisodeMessage, RunStatus
from services.actor.actor_loop import ActorLoop
from services.evaluation.greedy import RunEvaluator
from services.learner.agent import CheckpointClock, build_agent
from services.replay.core import LearnerProgress, Refused, ReplayCore

RESTORE_CHUNK = 256


class LocalTrainer:
    """Actor 0, the replay core and the agent of one run, in one process."""

    def __init__(
        self, cfg: Config, run: RunDir, resume: bool = False, threads: int | None = None
    ) -> None:
        self.threads = threads or single_process_threads(usable_cores(), cfg.run.torch_threads)
        torch.set_num_threads(self.threads)
        np.random.seed(cfg.run.seed % 2**32)
        self.cfg, self.run = cfg, run
        self.device = torch_device(cfg.run.device)
        self.graph: GoalGraph = run_graph(cfg)
        with ExitStack() as undo:  # a refused config or checkpoint leaves nothing open
            self.replay = ReplayCore(cfg, self.graph, run.replay)
            undo.callback(self.replay.close)
            self.actor = ActorLoop(cfg, 0, self.graph)
            undo.callback(self.actor.close)
            self.evaluator = RunEvaluator(cfg, self.graph, run, self.device)
            undo.callback(self.evaluator.close)
            self.agent = build_agent(
                cfg,
                run,
                self.graph,
                self.device,
                self.actor.load,
                threads=self.threads,
                evaluate=self.evaluator,
                resume=resume,
                background=False,
                generators={
                    "goals": self.actor.goal_rng,
                    "policy": self.actor.policy_rng,
                    "replay": self.replay.store.rng,
                },
                goal_sampler=self.actor.goals,
            )
            undo.pop_all()
        self.learner, self.recorder = self.agent.learner, self.agent.recorder
        self._pending: deque[EpisodeMessage] = deque()
        self.incarnation = new_incarnation().hex()  # this process's learner, for replay's limiter
        if resume:
            self._restore_replay()
        run.config.write_text(dump_toml(cfg))  # a resume may have changed the budget
        self.agent.publish()

    def _restore_replay(self) -> None:
        while self.replay.restore_step(RESTORE_CHUNK):
            pass
        stats = self.replay.restore_stats
        self.actor.observe_run_steps(self.replay.totals.env_steps)
        self.run.log({"event": "resume", "replay_episodes": len(self.replay.store), **vars(stats)})

    def checkpoint(self) -> None:
        """Sync replay, then write the agent's ``latest.pt``."""
        self.replay.sync()
        self.agent.checkpoint()

    # -- the hand-overs -----------------------------------------------------------------------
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
        while True:
            try:
                progress = LearnerProgress(self.incarnation, self.learner.updates)
                batch = self.replay.sample(size, progress)
            except Refused as refused:
                return refused.reason == "finished"
            self.agent.learn(batch_to_tensors(batch, self.device, self.cfg.model.heightmap_max_m))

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
        clock = CheckpointClock(self.cfg.learner.checkpoint_every_s)
        last_beat = time.monotonic()
        while True:
            done, record = self.round()
            if record is not None and on_log is not None:
                on_log(record)
            if done or self.recorder.target_reached is not None:
                break
            if on_beat is not None and time.monotonic() - last_beat >= beat_every_s:
                on_beat(self.status(), self.learner.updates)
                last_beat = time.monotonic()
            if clock.due():
                self.checkpoint()
        self.replay.sync()
        summary = self.agent.finish(self.status)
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
            self.recorder.close()
            self.replay.close()
            self.actor.close()
            self.evaluator.close()
