"""The replay core: store, rate limiter, resend recognition, segments, restore and run
totals of one run, without transport. Thread-safe (one lock); ``gspl train`` calls it
directly and the replay service is a thin Zenoh shell around it.

Insert protocol (``insert``): an episode is checked (every index and pixel, and at most
the (m+1)*H steps an episode can have), appended to its segment file, then stored and
counted in the run totals; or refused with a status the actor acts on (see
``common.wire.INSERT_STATUSES``): ``busy`` while an earlier run's segments are being
restored, ``rate_limited`` while the learner is behind the samples-per-insert ratio,
``finished`` once the run's env-step budget is spent. An episode already stored (a
resend after a lost confirmation) is answered ``duplicate`` and not stored twice. Every
reply carries the run's env steps so far, from which actors take their epsilon.
Sampling (``sample``) raises ``Refused`` with the reason.

Restart: ``restore_step`` brings back the episodes of the segment files written before
this core opened its own (checked as inserts are); inserts wait until it is done, so a
resend racing the restart is recognised and restored episodes never evict fresh ones.
The run totals come back from ``totals.json``, rewritten after every stored episode
(fsynced with the segments on ``sync``); a crash between the segment write and the
totals write leaves that one episode uncounted. Without a readable ``totals.json`` the
totals are recounted from the restored episodes, a lower bound once old segments have
been pruned (``totals_note`` says so). Restored steps fill the limiter's minimum size;
the learner's first sample request then gives the limiter the run's counts back (its env
steps, and the learner's updates), and a learner restored from an older checkpoint gets
the samples of its lost updates back (``_follow_learner``), so the update ratio holds
across restarts of either.
"""

from __future__ import annotations

import json
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path

from common.batch import Batch
from common.config import Config
from common.episode import max_episode_steps
from common.episode_digest import episode_digest, payload_digest
from common.goal_graph import GoalGraph
from common.run_totals import RunTotals
from common.wire import EpisodeMessage, InsertReply, RunStatus, encode
from services.methods import build_method
from services.replay.dedup import RecentEpisodes
from services.replay.rate_limiter import SampleToInsertRatio
from services.replay.segments import ReadStats, SegmentWriter, read_segments
from services.replay.store import ReplayStore

DEDUP_WINDOW = 65_536
"""Most recent stored episodes whose resends are recognised."""
TOTALS_FILE = "totals.json"
RETRY_AFTER_S = 0.1
"""What a rate-limited actor is told to wait before sending again."""
RESTORING_RETRY_S = 0.5
"""What an actor is told to wait while segments are being restored."""


@dataclass(frozen=True)
class LearnerProgress:
    """How far a learner has trained: its incarnation and update count."""

    incarnation: str
    updates: int


class Refused(Exception):
    """A sample request answered with a reason (``common.wire.REFUSAL_REASONS``) and a
    detail instead of data; ``malformed`` requests are also counted as such."""

    def __init__(self, reason: str, detail: str = "", malformed: bool = False) -> None:
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason, self.detail, self.malformed = reason, detail, malformed


def insert_slack_steps(cfg: Config) -> int:
    """Steps actors may run ahead of the ratio: two of the longest episodes per actor."""
    longest = max_episode_steps(cfg.policy.subgoal_max_steps, cfg.run.max_height)
    return 2 * longest * cfg.cluster.actors


class ReplayCore:
    """Everything replay does for one run, in ``folder`` (``runs/<name>/replay``)."""

    def __init__(self, cfg: Config, graph: GoalGraph, folder: Path) -> None:
        self.cfg, self.graph, self.folder = cfg, graph, folder
        self.max_bytes = cfg.cluster.max_message_bytes
        self.budget = cfg.run.env_steps
        self.store = ReplayStore(
            cfg.replay.capacity_episodes,
            graph,
            build_method(graph, cfg),
            seed=cfg.run.seed,
        )
        self.limiter = SampleToInsertRatio(
            spi=cfg.replay.samples_per_insert,
            min_size=cfg.learner.learning_starts,
            sample_slack=cfg.learner.batch_size,
            insert_slack=insert_slack_steps(cfg),
        )
        self.lock = threading.Lock()
        self.recent = RecentEpisodes(DEDUP_WINDOW)
        self.restore_stats = ReadStats()
        self.restored = 0
        self._learner: LearnerProgress | None = None  # the last asking learner's progress
        self.longest = max_episode_steps(cfg.policy.subgoal_max_steps, cfg.run.max_height)
        folder.mkdir(parents=True, exist_ok=True)
        self.totals_note = ""
        self.totals, self._recount = self._read_totals()
        # The restore generator lists the segment files on its first step: take that step
        # before the writer opens its new file, so only the files of earlier runs are read.
        self._restore_iter = read_segments(folder, self.max_bytes, self.restore_stats)
        self._restore_next = next(self._restore_iter, None)
        self.segments = SegmentWriter(folder)

    # -- inserting ----------------------------------------------------------------------------
    def insert(self, message: EpisodeMessage) -> InsertReply:
        """Store one episode per the insert protocol. Raises ValueError naming what is wrong
        with an episode the store refuses (nothing is then stored or written)."""
        payload = encode(message)  # one encoding for the digest and the segment record
        digest = payload_digest(payload)
        with self.lock:
            if self.restoring:
                return self._reply("busy", retry_after_s=RESTORING_RETRY_S)
            if digest in self.recent:
                return self._reply("duplicate")
            if self.finished:
                return self._reply("finished")
            if not self.limiter.can_insert():
                return self._reply("rate_limited", retry_after_s=RETRY_AFTER_S)
            self._check(message)
            self.segments.append_encoded(payload)  # on a failed write nothing is stored
            self.store.add(message.episode)
            self.recent.remember(digest)
            self.limiter.insert(message.episode.num_steps)
            self.totals.count(message, self.graph.name)
            self._write_totals()
            return self._reply("stored")

    def _check(self, message: EpisodeMessage) -> None:
        ours = self.cfg.model.heightmap_max_m
        if not math.isclose(message.heightmap_max_m, ours, rel_tol=1e-9):
            raise ValueError(
                f"episode heightmaps are stored over 0..{message.heightmap_max_m:g} m; this "
                f"run's range is 0..{ours:g} m (model.heightmap_max_m)"
            )
        steps = message.episode.num_steps
        if steps > self.longest:
            raise ValueError(
                f"episode has {steps} steps; an episode of this run has at most {self.longest}"
            )
        self.store.check(message.episode)

    def _reply(self, status: str, retry_after_s: float = 0.0) -> InsertReply:
        return InsertReply(status, self.totals.env_steps, self.totals.episodes, retry_after_s)

    @property
    def finished(self) -> bool:
        """True once the run's env-step budget has been inserted."""
        return self.totals.env_steps >= self.budget

    # -- sampling -----------------------------------------------------------------------------
    def _check_sample(self, n: int) -> None:
        ready = self.store.can_sample(self.cfg.learner.learning_starts)
        if ready and self.limiter.can_sample(n):
            return
        if self.finished:
            raise Refused("finished")
        raise Refused("rate_limited" if ready else "not_ready")

    def sample(self, n: int, learner: LearnerProgress | None = None) -> Batch:
        """A uniformly sampled batch of ``n`` transitions; raises Refused with the reason:
        ``not_ready`` (fewer than learning_starts steps), ``rate_limited`` (the learner is
        ahead of the ratio) or ``finished`` (the budget is spent and its updates drawn).
        ``learner`` is how far the asking learner has trained (``follow_learner``)."""
        with self.lock:
            if learner is not None:
                self._follow_learner(learner, n)
            self._check_sample(n)
            batch = self.store.sample(n)
            self.limiter.sample(n)
            return batch

    def _follow_learner(self, learner: LearnerProgress, n: int) -> None:
        """Keep the limiter's sampled count on what the learner has trained, so the update
        ratio holds across restarts: the first request after a restore takes the run's
        counts up again (its env steps, the learner's updates x ``n``); a request of a new
        learner incarnation that has fewer updates than the last one (restored from an
        older checkpoint) gives the lost updates' samples back."""
        last = self._learner
        if last is None:
            if self.restored:
                self.limiter.rebase(self.totals.env_steps, learner.updates * n)
        elif learner.incarnation != last.incarnation:
            self.limiter.rollback(max(0, last.updates - learner.updates) * n)
        if (
            last is None
            or learner.incarnation != last.incarnation
            or learner.updates > last.updates
        ):
            self._learner = learner

    # -- status -------------------------------------------------------------------------------
    def status(self) -> RunStatus:
        """The run totals and the fill, as a wire message."""
        with self.lock:
            t = self.totals
            success, progress = t.mean_success(), t.mean_progress()
            return RunStatus(
                env_steps=t.env_steps,
                episodes=t.episodes,
                stored_episodes=len(self.store),
                stored_steps=self.store.num_steps,
                sampled=self.limiter.sampled,
                finished=self.finished,
                recent_success=-1.0 if success is None else success,
                recent_progress=-1.0 if progress is None else progress,
                goal_attempts=dict(t.goal_attempts),
                goal_successes=dict(t.goal_successes),
                subgoal_attempts=dict(t.subgoal_attempts),
                subgoal_successes=dict(t.subgoal_successes),
            )

    # -- restore and persistence --------------------------------------------------------------
    @property
    def restoring(self) -> bool:
        """True while segments of an earlier run are still to be read."""
        return self._restore_next is not None

    def restore_step(self, max_episodes: int) -> bool:
        """Restore up to ``max_episodes`` stored episodes; True while more remain. Records
        that fail the insert checks are counted as corrupt and skipped."""
        pending: list[EpisodeMessage] = []
        while self._restore_next is not None and len(pending) < max_episodes:
            pending.append(self._restore_next)
            self._restore_next = next(self._restore_iter, None)
        with self.lock:
            for message in pending:
                try:
                    self._check(message)
                except ValueError:
                    self.restore_stats.corrupt += 1
                    continue
                self.store.add(message.episode)
                self.recent.remember(episode_digest(message))
                self.limiter.fill(message.episode.num_steps)
                if self._recount:
                    self.totals.count(message, self.graph.name)
                self.restored += 1
            if self._restore_next is None and self._recount:
                self._recount = False
                self._write_totals()
        return self.restoring

    def abandon_restore(self) -> None:
        """Stop restoring (after an unreadable segment): serve what was restored."""
        with self.lock:
            self._restore_next = None
            if self._recount:
                self._recount = False
                self._write_totals()

    def sync(self) -> None:
        """Flush the segment and the totals to disk; drop segments beyond capacity."""
        with self.lock:
            self.segments.sync()
            self.segments.prune(self.cfg.replay.capacity_episodes)
            self._write_totals(durable=True)

    def close(self) -> None:
        """Sync and close the open segment."""
        self.sync()
        with self.lock:
            self.segments.close()

    def _read_totals(self) -> tuple[RunTotals, bool]:
        """The saved totals, or empty ones to recount from the restored episodes (True)."""
        path = self.folder / TOTALS_FILE
        if not path.exists():
            return RunTotals(), True
        try:
            return RunTotals.from_dict(json.loads(path.read_text(encoding="utf-8"))), False
        except (OSError, ValueError) as exc:
            self.totals_note = (
                f"{path}: unreadable run totals ({exc}); recounting them from the stored "
                "episodes, which misses any pruned from disk"
            )
            return RunTotals(), True

    def _write_totals(self, durable: bool = False) -> None:
        path = self.folder / TOTALS_FILE
        tmp = path.with_suffix(".tmp")
        with tmp.open("w", encoding="utf-8") as fh:
            json.dump(self.totals.to_dict(), fh)
            if durable:
                fh.flush()
                os.fsync(fh.fileno())
        os.replace(tmp, path)
