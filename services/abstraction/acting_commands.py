"""Acting with a classifier against acting with the privileged abstraction, on the same
simulator seeds: `gspl abstraction act` (the scripted oracle as the subgoal policy) and
`gspl eval --abstraction learned:CKPT` (a checkpoint's greedy policy)."""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from common.episode import reference_heightmap_max_m
from common.goal_sets import parse_goal_set
from common.progress_bar import progress_bar
from services.abstraction.acting_comparison import (
    AbstractionComparison,
    compare_abstractions,
    comparison_json,
    comparison_markdown,
)
from services.abstraction.classifier import LearnedAbstraction, open_learned_abstraction
from services.abstraction.command_error import CommandError
from services.abstraction.torch_setup import command_device
from services.actor.episode_loop import Env
from services.actor.evaluate import GoalResult, Score, markdown_table, write_report
from services.actor.evaluate import evaluate as run_trials
from services.actor.oracle_policy import subgoal_policy
from services.blocks.env import BlockEnv
from services.evaluation.greedy import greedy_evaluation
from services.evaluation.request import EvalRequest, evaluation_setup
from services.methods import acting_rule

Episodes = Callable[
    [Sequence[Env], Sequence[BlockEnv], Score | None, Callable[[Any], None]], list[GoalResult]
]
"""One evaluation over envs (with the simulators under them), scored by the hook (None: the
episode's own), calling back after every episode."""


def compare_with_bar(
    name: str,
    episodes: int,
    quiet: bool,
    make_env: Callable[[int], BlockEnv],
    num_envs: int,
    classifier: LearnedAbstraction,
    run_episodes: Episodes,
) -> AbstractionComparison:
    """``compare_abstractions`` of ``run_episodes``, ``episodes`` a run, under one progress
    bar over both runs."""
    with progress_bar(name, quiet) as progress:
        task = progress.add_task(name, total=2 * episodes, info="privileged")

        def run(
            envs: Sequence[Env], simulators: Sequence[BlockEnv], score: Score | None
        ) -> list[GoalResult]:
            progress.update(task, info="privileged" if score is None else "learned")
            return run_episodes(envs, simulators, score, lambda _: progress.advance(task))

        return compare_abstractions(make_env, num_envs, classifier, run)


def act(
    ckpt: Path,
    max_height: int | None,
    goals: str | None,
    trials: int,
    seed: int,
    place_jitter_px: int,
    yaw_noise: float,
    out: Path | None,
    device: str,
    threads: int,
    quiet: bool,
) -> dict[str, Any]:
    """The scripted oracle over Λ_h's end goals or a goal set, acting with the privileged
    abstraction and with the classifier ``ckpt``; ``comparison_json``'s report, also
    written to ``out`` when given. CommandError for a bad goal set or checkpoint."""
    if (max_height is None) == (goals is None):
        raise CommandError("give exactly one of --max-height H or --goals SET")
    dev = command_device(device, threads)
    try:
        classifier, graph = open_learned_abstraction(ckpt, dev)
        indices = graph.end_goals(max_height) if max_height else parse_goal_set(graph, goals or "")
    except (ValueError, FileNotFoundError) as exc:
        raise CommandError(str(exc)) from None
    if not indices:
        raise CommandError(f"the goal set {goals!r} has no goals in {ckpt}'s graph")
    heightmap_max_m = reference_heightmap_max_m(max(graph.height(g) for g in indices))
    start = time.perf_counter()

    def run(
        envs: Sequence[Env],
        simulators: Sequence[BlockEnv],
        score: Score | None,
        on_episode: Callable[[Any], None],
    ) -> list[GoalResult]:
        (simulator,) = simulators  # the oracle acts on one env
        return run_trials(
            envs,
            graph,
            indices,
            trials,
            subgoal_policy(simulator, place_jitter_px=place_jitter_px, jitter_seed=seed),
            acting_rule("ours"),
            on_episode=on_episode,
            heightmap_max_m=heightmap_max_m,
            score=score,
        )

    comparison = compare_with_bar(
        "act",
        len(indices) * trials,
        quiet,
        lambda i: BlockEnv(graph, seed=seed + i, reset_yaw_noise=yaw_noise),
        1,
        classifier,
        run,
    )
    meta = {
        "classifier": str(ckpt),
        "objects": ",".join(graph.objects),
        "max_height": max_height,
        "goal_set": goals,
        "policy": "oracle",
        "trials": trials,
        "seed": seed,
        "place_jitter_px": place_jitter_px,
        "yaw_noise_rad": yaw_noise,
    }
    doc = comparison_json(comparison, graph, f"learned:{ckpt}", meta)
    doc["seconds"] = round(time.perf_counter() - start, 1)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(doc, indent=2) + "\n")
    return doc


def learned_evaluation(abstraction: str, request: EvalRequest) -> tuple[dict[str, Any], str]:
    """`gspl eval --abstraction learned:CKPT`: the greedy policy of the request's checkpoint
    over its goals twice on the same
    simulator seeds, with the privileged abstraction and acting with the classifier of
    ``abstraction`` (learned:CKPT; scored by the privileged one); writes privileged/ and
    learned/ reports and comparison.json, returns (comparison, markdown). ValueError for
    another ``abstraction``."""
    kind, _, path = abstraction.partition(":")
    if kind != "learned" or not path:
        raise ValueError(f"--abstraction must be privileged or learned:CKPT, got {abstraction!r}")
    model, cfg, graph, goals, device = evaluation_setup(request)
    classifier = open_learned_abstraction(Path(path), device, graph)[0]

    def run(
        envs: Sequence[Env],
        _: Sequence[BlockEnv],
        score: Score | None,
        on_episode: Callable[[Any], None],
    ) -> list[GoalResult]:
        return greedy_evaluation(
            model, graph, cfg, goals, request.trials, envs, device, on_episode, score=score
        )

    comparison = compare_with_bar(
        "eval",
        len(goals) * request.trials,
        request.quiet,
        lambda i: BlockEnv(graph, seed=request.seed + i, config=cfg.env),
        request.num_envs,
        classifier,
        run,
    )
    meta = request.meta(cfg)
    out_dir = request.out or request.checkpoint.parent.parent / "eval" / "abstraction"
    write_report(
        comparison.privileged, {**meta, "abstraction": "privileged"}, out_dir / "privileged"
    )
    write_report(comparison.learned, {**meta, "abstraction": abstraction}, out_dir / "learned")
    doc = comparison_json(comparison, graph, abstraction, {**meta, "classifier": path})
    (out_dir / "comparison.json").write_text(json.dumps(doc, indent=2) + "\n")
    md = (
        f"{comparison_markdown(doc)}\n\n## privileged\n\n{markdown_table(comparison.privileged)}"
        f"\n## learned\n\n{markdown_table(comparison.learned)}"
    )
    return doc, md
