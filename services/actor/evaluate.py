"""Evaluation: run a policy over a goal set, N trials per goal, and report success and progress."""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from common.goal_graph import GoalGraph
from services.actor.episode_loop import Env, SubgoalEpisode
from services.actor.episode_pool import Choose, EpisodePool
from services.methods import ActingRule, SubgoalSource
from services.planner.search import Planner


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


def evaluate(
    envs: Sequence[Env],
    graph: GoalGraph,
    goals: Sequence[int],
    trials: int,
    choose: Choose,
    acting: ActingRule,
    subgoal_max_steps: int = 4,
    on_episode: Any = None,
    *,
    heightmap_max_m: float,
    subgoals: SubgoalSource | None = None,
) -> list[GoalResult]:
    """Run ``trials`` episodes per goal with ``choose`` (greedy for a real evaluation),
    subgoals from ``subgoals`` (default: the planner); episode records store heightmaps
    over 0..``heightmap_max_m`` metres."""
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    planner = subgoals or Planner(graph)
    max_height = max(graph.height(g) for g in goals)
    jobs = [g for g in goals for _ in range(trials)][::-1]
    results = {g: GoalResult(g, graph.name(g), 0, 0, 0.0) for g in goals}

    def start(i: int) -> SubgoalEpisode | None:
        if not jobs:
            return None
        return SubgoalEpisode(
            envs[i],
            graph,
            planner,
            jobs.pop(),
            acting,
            subgoal_max_steps,
            max_height,
            heightmap_max_m=heightmap_max_m,
        )

    pool = EpisodePool(len(envs), start)
    while pool.active:
        _, finished = pool.step(choose)
        for outcome in finished:
            result = results[outcome.episode.end_goal]
            result.trials += 1
            result.successes += int(outcome.success)
            result.progress_sum += outcome.progress
            if on_episode is not None:
                on_episode(outcome)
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
