"""Acting with the privileged abstraction and with a classifier, on the same simulator seeds.

``compare_abstractions`` runs one evaluation twice: on plain ``BlockEnv``s, and on the same
seeds wrapped in ``LearnedAbstractionEnv`` so that planning and subgoal checks use the
classifier's reading, every trial still scored by the privileged abstraction. The policy
is the caller's (a Q-network's greedy policy, or the scripted oracle), so the difference
between the two runs is what the classifier's errors cost.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from common.goal_graph import AbstractState, GoalGraph
from services.abstraction.learned_env import (
    LearnedAbstractionEnv,
    StateClassifier,
    privileged_score,
)
from services.actor.episode_loop import Env
from services.actor.evaluate import GoalResult, Score, results_json, summary
from services.blocks.env import BlockEnv

RunEvaluation = Callable[[Sequence[Env], Sequence[BlockEnv], Score | None], list[GoalResult]]
"""One evaluation over the given envs (with the simulators under them: the same objects
for the privileged run), scored by the hook (None: the episode's own)."""


@dataclass
class AbstractionComparison:
    """Both runs' results, what the classifier did, and every reading it made as
    (privileged state, classifier's state)."""

    privileged: list[GoalResult]
    learned: list[GoalResult]
    acting: dict[str, int]
    read_pairs: Counter[tuple[AbstractState, AbstractState]]

    @property
    def agreement(self) -> float:
        """Fraction of the classifier's readings equal to the privileged abstraction."""
        return self.acting["agreed"] / max(self.acting["readings"], 1)


def compare_abstractions(
    make_env: Callable[[int], BlockEnv],
    num_envs: int,
    classifier: StateClassifier,
    run: RunEvaluation,
) -> AbstractionComparison:
    """``run`` on envs ``make_env(0..num_envs-1)`` with the privileged abstraction, then on
    fresh envs of the same seeds acting with ``classifier``; closes every env."""
    privileged_envs: list[BlockEnv] = []
    learned_envs: list[LearnedAbstractionEnv] = []
    try:
        privileged_envs.extend(make_env(i) for i in range(num_envs))
        learned_envs.extend(LearnedAbstractionEnv(make_env(i), classifier) for i in range(num_envs))
        privileged = run(privileged_envs, privileged_envs, None)
        learned = run(learned_envs, [e.env for e in learned_envs], privileged_score(learned_envs))
    finally:
        for env in [*privileged_envs, *learned_envs]:
            env.close()
    acting = Counter[str]()
    read_pairs = Counter[tuple[AbstractState, AbstractState]]()
    for env in learned_envs:
        acting.update(asdict(env.stats))
        read_pairs.update(env.read_pairs)
    return AbstractionComparison(privileged, learned, dict(acting), read_pairs)


def comparison_json(
    comparison: AbstractionComparison,
    graph: GoalGraph,
    learned_label: str,
    meta: dict[str, Any],
    top: int = 10,
) -> dict[str, Any]:
    """The JSON report: both runs, the drop in success and progress (with the standard
    error of the success drop over goals, each goal's two runs paired), success by the
    goal's height, the readings' agreement by the height of the privileged state they read,
    and the ``top`` most frequent misreadings (of ``misread_total``)."""
    p, q = summary(comparison.privileged), summary(comparison.learned)
    drops = [
        a.success_rate - b.success_rate
        for a, b in zip(comparison.privileged, comparison.learned, strict=True)
    ]
    success_by_height: dict[str, dict[str, Any]] = {}
    for h in sorted({graph.height(r.goal) for r in comparison.privileged}):
        rows = [
            (a, b)
            for a, b in zip(comparison.privileged, comparison.learned, strict=True)
            if graph.height(a.goal) == h
        ]
        success_by_height[str(h)] = {
            "goals": len(rows),
            "privileged": round(sum(a.success_rate for a, _ in rows) / len(rows), 4),
            "learned": round(sum(b.success_rate for _, b in rows) / len(rows), 4),
        }
    readings: Counter[int] = Counter()
    agreed: Counter[int] = Counter()
    for (truth, got), n in comparison.read_pairs.items():
        h = graph.height(truth.structure)
        readings[h] += n
        agreed[h] += n * (truth == got)
    agreement_by_height = {
        str(h): {"readings": readings[h], "agreement": round(agreed[h] / readings[h], 4)}
        for h in sorted(readings)
    }
    misread = sorted(
        ((n, truth, got) for (truth, got), n in comparison.read_pairs.items() if truth != got),
        key=lambda t: (-t[0], t[1], t[2]),
    )
    return {
        **meta,
        "privileged": results_json(comparison.privileged, {"abstraction": "privileged"}),
        "learned": {
            **results_json(comparison.learned, {"abstraction": learned_label}),
            "acting": {**comparison.acting, "agreement": round(comparison.agreement, 4)},
        },
        "drop": {
            "success": round(p["success"] - q["success"], 4),
            "progress": round(p["progress"] - q["progress"], 4),
            "success_se": paired_standard_error(drops),
        },
        "success_by_height": success_by_height,
        "agreement_by_height": agreement_by_height,
        "misread_total": sum(n for n, _, _ in misread),
        "misread": [
            {"count": n, "true": graph.state_label(truth), "read": graph.state_label(got)}
            for n, truth, got in misread[:top]
        ],
    }


def paired_standard_error(differences: Sequence[float]) -> float | None:
    """The standard error of the mean of paired ``differences`` (None for fewer than two)."""
    n = len(differences)
    if n < 2:
        return None
    mean = sum(differences) / n
    variance = sum((d - mean) ** 2 for d in differences) / (n - 1)
    return round(math.sqrt(variance / n), 4)


def comparison_markdown(doc: dict[str, Any]) -> str:
    """The summary lines of ``comparison_json``'s report."""
    p, q = doc["privileged"]["summary"], doc["learned"]["summary"]
    acting = doc["learned"]["acting"]
    lines = [
        f"privileged abstraction: success {p['success']:.1%}, progress {p['progress']:.1%}",
        f"learned abstraction:    success {q['success']:.1%}, progress {q['progress']:.1%}"
        f" (drop {100 * doc['drop']['success']:.1f}{_plus_minus(doc['drop']['success_se'])}"
        " points of success)",
        f"classifier: {acting['agreement']:.1%} of {acting['readings']} readings agreed with"
        f" the privileged abstraction; {acting['claimed']} episodes claimed,"
        f" {acting['scored']} succeeded, {acting['refused_starts']} refused at reset",
    ]
    for h, row in doc["success_by_height"].items():
        lines.append(
            f"  goals of height {h} ({row['goals']}): success {row['privileged']:.1%}"
            f" -> {row['learned']:.1%}"
        )
    for h, row in doc["agreement_by_height"].items():
        lines.append(
            f"  states of height {h}: {row['agreement']:.1%} of {row['readings']} readings agree"
        )
    lines.append(f"  {doc['misread_total']} misreadings, the most frequent:")
    lines += [f"    {m['count']}x {m['true']} read as {m['read']}" for m in doc["misread"]]
    return "\n".join(lines)


def _plus_minus(se: float | None) -> str:
    return "" if se is None else f" ± {100 * se:.1f}"
