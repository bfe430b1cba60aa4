"""The single-process trainer: Algorithm 1 with double DQN, read top to bottom.

Several simulators are stepped in turn with one batched action choice per round;
finished episodes go to the replay store (and to append-only segments on disk so a
resumed run gets its replay back; with ``replay.priority_exponent`` > 0 batches are
drawn by priority, and a resumed run starts every restored step at top priority); the
learner makes ``updates_per_env_step``
updates per environment step once ``learning_starts`` steps are stored. Metrics are
appended to ``runs/<name>/metrics.jsonl`` under CleanRL-style names, checkpoints
written on a timer and at the end.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np
import torch

from common.config import Config, config_to_dict, dump_toml
from common.episode import max_episode_steps
from common.goal_graph import GoalGraph, default_graph
from common.model import QNetwork, torch_device
from common.wire import EpisodeMessage
from services.actor.env import BlockEnv
from services.actor.episode_loop import EpisodeOutcome, PolicyInput
from services.actor.episode_pool import EpisodePool, training_episodes
from services.actor.evaluate import summary
from services.actor.policy import LinearSchedule, Policy
from services.learner.checkpoint import load_checkpoint, save_checkpoint
from services.learner.ddqn import DDQNLearner
from services.learner.run_dir import RunDir
from services.local.evaluation import greedy_evaluation
from services.planner.search import Planner
from services.replay.priorities import StepPriorities
from services.replay.segments import ReadStats, SegmentWriter, read_segments
from services.replay.store import ReplayStore, batch_to_tensors

LOG_EVERY_STEPS = 250
WINDOW_EPISODES = 100


@dataclass
class Counters:
    """What a resumed run carries on from: totals since the run began."""

    env_steps: int = 0
    episodes: int = 0
    updates_due: float = 0.0
    goal_attempts: dict[str, int] = field(default_factory=dict)
    goal_successes: dict[str, int] = field(default_factory=dict)
    subgoal_attempts: dict[str, int] = field(default_factory=dict)
    subgoal_successes: dict[str, int] = field(default_factory=dict)

    def count_goal(self, name: str, success: bool) -> None:
        """One episode towards end goal ``name``."""
        _tally(self.goal_attempts, self.goal_successes, name, success)

    def count_subgoal(self, name: str, success: bool) -> None:
        """One subgoal pursued (reached or not) within an episode."""
        _tally(self.subgoal_attempts, self.subgoal_successes, name, success)


def _tally(attempts: dict[str, int], successes: dict[str, int], name: str, ok: bool) -> None:
    attempts[name] = attempts.get(name, 0) + 1
    successes[name] = successes.get(name, 0) + int(ok)


@dataclass
class Window:
    """Recent figures for logging and the progress bar."""

    success: deque = field(default_factory=lambda: deque(maxlen=WINDOW_EPISODES))
    progress: deque = field(default_factory=lambda: deque(maxlen=WINDOW_EPISODES))
    losses: list[float] = field(default_factory=list)


def step_priorities(cfg: Config) -> StepPriorities | None:
    """Prioritized replay's step priorities when ``replay.priority_exponent`` > 0."""
    alpha = cfg.replay.priority_exponent
    if alpha <= 0:
        return None
    longest = max_episode_steps(cfg.policy.subgoal_max_steps, cfg.run.max_height)
    return StepPriorities(cfg.replay.capacity_episodes, longest, alpha)


def seed_everything(seed: int) -> None:
    """Seed the global RNGs torch and numpy use."""
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)


class LocalTrainer:
    """Owns the simulators, policy, replay and learner of one run."""

    def __init__(self, cfg: Config, run: RunDir, resume: bool = False) -> None:
        self.cfg, self.run = cfg, run
        seed_everything(cfg.run.seed)
        if cfg.run.torch_threads > 0:
            torch.set_num_threads(cfg.run.torch_threads)
        self.device = torch_device(cfg.run.device)
        self.graph: GoalGraph = default_graph()
        self.planner = Planner(self.graph)
        self.end_goals = self.graph.end_goals(cfg.run.max_height)
        self.rngs = {
            "goals": np.random.default_rng([cfg.run.seed, 1]),
            "policy": np.random.default_rng([cfg.run.seed, 2]),
        }
        self.learner = DDQNLearner(
            QNetwork(self.graph.state_size, cfg.model.width), cfg.learner, self.device
        )
        self.policy = Policy(self.learner.online, self.graph, self.device, cfg.policy)
        self.store = ReplayStore(
            cfg.replay.capacity_episodes,
            self.graph,
            cfg.run.method,
            seed=cfg.run.seed,
            priorities=step_priorities(cfg),
        )
        self.beta = LinearSchedule(cfg.replay.importance_exponent, 1.0, cfg.run.env_steps)
        self.rngs["replay"] = self.store.rng
        self.schedule = LinearSchedule(
            cfg.policy.eps_start, cfg.policy.eps_end, cfg.policy.eps_anneal_steps
        )
        self.counters = Counters()
        self.window = Window()
        if resume:
            self._resume()
        else:
            run.config.write_text(dump_toml(cfg))
        self.segments = SegmentWriter(run.replay)
        self.eval_envs: list[BlockEnv] = []
        self.envs = [
            BlockEnv(self.graph, seed=cfg.run.seed * 1000 + i, config=cfg.env)
            for i in range(cfg.env.num_envs)
        ]

    # -- resume -------------------------------------------------------------------------------
    def _resume(self) -> None:
        path = self.run.latest_checkpoint
        if not path.exists():
            raise FileNotFoundError(f"cannot resume: no checkpoint at {path}")
        extra = load_checkpoint(path, self.learner, generators=self.rngs)
        self.counters = Counters(**extra["counters"])
        stats = ReadStats()
        for message in read_segments(self.run.replay, stats=stats):
            self.store.add(message.episode)
        self.run.log({"event": "resume", "replay_episodes": len(self.store), **vars(stats)})

    def checkpoint(self) -> None:
        """Write ``latest.pt`` (learner, counters, RNGs) atomically."""
        extra = {
            "counters": asdict(self.counters),
            "config": config_to_dict(self.cfg),
            "state_size": self.graph.state_size,
        }
        save_checkpoint(self.run.latest_checkpoint, self.learner, extra, generators=self.rngs)

    # -- one round ----------------------------------------------------------------------------
    def _choose(self, inputs: list[PolicyInput]) -> list[tuple[int, int]]:
        eps = self.schedule(self.counters.env_steps)
        return self.policy.choose(inputs, eps, self.rngs["policy"])

    def _record(self, outcome: EpisodeOutcome) -> None:
        c, w = self.counters, self.window
        self.store.add(outcome.episode)
        message = EpisodeMessage(
            outcome.episode,
            actor_id=0,
            policy_version=self.learner.updates,
            seed=self.cfg.run.seed,
            actor_env_steps=c.env_steps,
            episode_index=c.episodes,
        )
        self.segments.append(message, flush=False)
        c.episodes += 1
        w.success.append(float(outcome.success))
        w.progress.append(outcome.progress)
        c.count_goal(self.graph.name(outcome.episode.end_goal), outcome.success)
        for subgoal, reached in outcome.subgoal_results:
            c.count_subgoal(self.graph.name(subgoal), reached)

    def _learn(self, new_steps: int) -> None:
        c = self.counters
        c.updates_due += self.cfg.learner.updates_per_env_step * new_steps
        if not self.store.can_sample(self.cfg.learner.learning_starts):
            c.updates_due = min(c.updates_due, 1.0)
            return
        while c.updates_due >= 1.0:
            info = self._update()
            self.window.losses.append(float(info["loss"]))
            c.updates_due -= 1.0

    def _update(self) -> dict[str, float | int]:
        size = self.cfg.learner.batch_size
        if self.store.priorities is None:
            return self.learner.update(batch_to_tensors(self.store.sample(size), self.device))
        sample = self.store.sample_prioritized(size, self.beta(self.counters.env_steps))
        weights = torch.from_numpy(sample.weights).to(self.device)
        info = self.learner.update(batch_to_tensors(sample.batch, self.device), weights)
        self.store.update_priorities(sample, self.learner.last_td_errors.cpu().numpy())
        return info

    # -- the loop -----------------------------------------------------------------------------
    def train(self, on_log: Callable[[dict[str, Any]], None] | None = None) -> dict[str, Any]:
        """Run until ``run.env_steps``; returns the last metrics record."""
        total = self.cfg.run.env_steps
        start = training_episodes(self.envs, self.graph, self.planner, self.cfg, self.rngs["goals"])
        pool = EpisodePool(len(self.envs), start)
        started, start_steps = time.perf_counter(), self.counters.env_steps
        last_log, last_ckpt = self.counters.env_steps, time.monotonic()
        every = self.cfg.eval.every_env_steps
        next_eval = (self.counters.env_steps // every + 1) * every if every else None
        record: dict[str, Any] = {}
        while self.counters.env_steps < total:
            steps, finished = pool.step(self._choose)
            self.counters.env_steps += steps
            for outcome in finished:
                self._record(outcome)
            self._learn(steps)
            done = self.counters.env_steps >= total
            if self.counters.env_steps - last_log >= LOG_EVERY_STEPS or done:
                elapsed = time.perf_counter() - started
                sps = (self.counters.env_steps - start_steps) / max(elapsed, 1e-9)
                record = self._log(sps)
                last_log = self.counters.env_steps
                if on_log is not None:
                    on_log(record)
            if next_eval is not None and self.counters.env_steps >= next_eval and not done:
                record = {**record, **self.evaluate_now()}
                next_eval += every
            if done or time.monotonic() - last_ckpt >= self.cfg.learner.checkpoint_every_s:
                self.segments.sync()
                self.segments.prune(self.cfg.replay.capacity_episodes)
                self.checkpoint()
                last_ckpt = time.monotonic()
        return record

    def evaluate_now(self) -> dict[str, Any]:
        """Greedy evaluation on Λ_h with separate simulators; logged as ``eval/*``."""
        if not self.eval_envs:
            seed = self.cfg.run.seed * 1000 + 500
            self.eval_envs = [
                BlockEnv(self.graph, seed=seed + i, config=self.cfg.env)
                for i in range(len(self.envs))
            ]
        results = greedy_evaluation(
            self.learner.online,
            self.graph,
            self.cfg,
            self.end_goals,
            self.cfg.eval.trials,
            self.eval_envs,
            self.device,
        )
        figures = summary(results)
        record = {
            "eval/success": round(figures["success"], 4),
            "eval/progress": round(figures["progress"], 4),
            "eval/worst_goal": figures["worst_goal"],
            "eval/per_goal": {r.name: r.success_rate for r in results},
        }
        self.run.log({"event": "eval", "env_steps": self.counters.env_steps, **record})
        return record

    def _log(self, sps: float) -> dict[str, Any]:
        c, w = self.counters, self.window
        record = {
            "env_steps": c.env_steps,
            "episodes": c.episodes,
            "updates": self.learner.updates,
            "target_syncs": self.learner.target_syncs,
            "replay_episodes": len(self.store),
            "charts/epsilon": round(self.schedule(c.env_steps), 4),
            "charts/SPS": round(sps, 2),
            "charts/success_rate": round(float(np.mean(w.success)), 4) if w.success else None,
            "charts/progress": round(float(np.mean(w.progress)), 4) if w.progress else None,
            "losses/td_loss": round(float(np.mean(w.losses)), 6) if w.losses else None,
            "goals/attempts": dict(c.goal_attempts),
            "goals/successes": dict(c.goal_successes),
            "subgoals/attempts": dict(c.subgoal_attempts),
            "subgoals/successes": dict(c.subgoal_successes),
        }
        w.losses.clear()
        self.run.log(record)
        return record

    def close(self) -> None:
        """Close simulators and the replay segment."""
        self.segments.close()
        for env in self.envs + self.eval_envs:
            env.close()
