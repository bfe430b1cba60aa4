"""Evaluation: run a policy over a goal set, N trials per goal, and report success and progress."""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from common.goal_graph import GoalGraph
from services.actor.episode_loop import Env, EpisodeOutcome, SubgoalEpisode
from services.actor.episode_pool import Choose
from services.methods import ActingRule, SubgoalSource
from services.planner.search import NoPathError, Planner


@dataclass
class GoalResult:
    """Success and progress of one goal over its trials."""

    goal: int
    name: str
    trials: int
    successes: int
    progress_sum: float

    @property
    def success_rate(self) -> float:
        """Fraction of trials that built the goal."""
        return self.successes / self.trials if self.trials else 0.0

    @property
    def mean_progress(self) -> float:
        """Mean fraction of the goal's blocks correctly placed at the end."""
        return self.progress_sum / self.trials if self.trials else 0.0


Score = Callable[[int, int, EpisodeOutcome | None], tuple[bool, float]]
"""(environment index, goal, outcome) -> the trial's (success, progress); the outcome is
None for a trial whose start had no subgoal to pursue."""


def evaluate(
    envs: Sequence[Env],
    graph: GoalGraph,
    goals: Sequence[int],
    trials: int,
    choose: Choose,
    acting: ActingRule,
    subgoal_max_steps: int = 4,
    on_episode: Callable[[EpisodeOutcome | None], None] | None = None,
    *,
    heightmap_max_m: float,
    subgoals: SubgoalSource | None = None,
    score: Score | None = None,
) -> list[GoalResult]:
    """Run ``trials`` episodes per goal with ``choose`` (greedy for a real evaluation),
    subgoals from ``subgoals`` (default: the planner); episode records store heightmaps
    over 0..``heightmap_max_m`` metres. A trial whose start has no path to its goal
    fails at once. ``score`` judges each trial (default: the episode's own success and
    progress); ``on_episode`` gets each outcome as scored (None for a refused start)."""
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    planner = subgoals or Planner(graph)
    max_height = max(graph.height(g) for g in goals)
    jobs = [g for g in goals for _ in range(trials)][::-1]
    results = {g: GoalResult(g, graph.name(g), 0, 0, 0.0) for g in goals}

    def record(i: int, goal: int, outcome: EpisodeOutcome | None) -> None:
        if score is not None:
            success, progress = score(i, goal, outcome)
        elif outcome is None:
            success, progress = False, envs[i].progress(goal)
        else:
            success, progress = outcome.success, outcome.progress
        result = results[goal]
        result.trials += 1
        result.successes += int(success)
        result.progress_sum += progress
        if on_episode is not None:
            on_episode(
                None if outcome is None else replace(outcome, success=success, progress=progress)
            )

    def start(i: int) -> SubgoalEpisode | None:
        while jobs:
            goal = jobs.pop()
            try:
                return SubgoalEpisode(
                    envs[i],
                    graph,
                    planner,
                    goal,
                    acting,
                    subgoal_max_steps,
                    max_height,
                    heightmap_max_m=heightmap_max_m,
                )
            except NoPathError:
                record(i, goal, None)
        return None

    episodes = [start(i) for i in range(len(envs))]
    while any(ep is not None for ep in episodes):
        live = [(i, ep) for i, ep in enumerate(episodes) if ep is not None]
        actions = choose([ep.policy_input() for _, ep in live])
        for (i, ep), (px, py) in zip(live, actions, strict=True):
            outcome = ep.advance(int(px), int(py))
            if outcome is not None:
                record(i, ep.end_goal, outcome)
                episodes[i] = start(i)
    return [results[g] for g in goals]


def summary(results: Sequence[GoalResult]) -> dict[str, Any]:
    """Overall figures: mean success and progress over goals, the hardest goal."""
    worst = min(results, key=lambda r: r.success_rate)
    n = len(results)
    return {
        "goals": n,
        "trials_per_goal": results[0].trials if results else 0,
        "success": sum(r.success_rate for r in results) / n,
        "progress": sum(r.mean_progress for r in results) / n,
        "worst_goal": worst.name,
        "worst_success": worst.success_rate,
    }


def results_json(results: Sequence[GoalResult], meta: dict[str, Any]) -> dict[str, Any]:
    """The JSON document `gspl eval` prints and saves."""
    per_goal = [
        {**asdict(r), "success": r.success_rate, "progress": r.mean_progress} for r in results
    ]
    for row in per_goal:
        del row["progress_sum"]
    return {**meta, "summary": summary(results), "per_goal": per_goal}


def markdown_table(results: Sequence[GoalResult], columns: int = 8) -> str:
    """Per-structure table in the paper's layout: structures across, success and progress below."""
    lines: list[str] = []
    for start in range(0, len(results), columns):
        chunk = results[start : start + columns]
        lines.append("| | " + " | ".join(f"`{r.name}`" for r in chunk) + " |")
        lines.append("|---" * (len(chunk) + 1) + "|")
        lines.append(
            "| *Success* | " + " | ".join(f"{100 * r.success_rate:.0f}%" for r in chunk) + " |"
        )
        lines.append(
            "| *Progress* | " + " | ".join(f"{100 * r.mean_progress:.0f}%" for r in chunk) + " |"
        )
        lines.append("")
    return "\n".join(lines)


def write_report(results: Sequence[GoalResult], meta: dict[str, Any], out_dir: Path) -> Path:
    """Save ``eval.json`` and ``eval.md`` under ``out_dir``; returns the JSON path."""
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = results_json(results, meta)
    path = out_dir / "eval.json"
    path.write_text(json.dumps(doc, indent=2) + "\n")
    s = doc["summary"]
    header = (
        f"# Evaluation: {meta.get('checkpoint', '')}\n\n"
        f"{s['goals']} goals x {s['trials_per_goal']} trials: success {100 * s['success']:.1f}%,"
        f" progress {100 * s['progress']:.1f}%, hardest `{s['worst_goal']}`"
        f" {100 * s['worst_success']:.0f}%\n\n"
    )
    (out_dir / "eval.md").write_text(header + markdown_table(results))
    return path
