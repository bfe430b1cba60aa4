"""Run folders (``runs/<name>/``) read into typed records: config, evaluations, status.

A run folder holds ``config.toml`` and ``metrics.jsonl``; ``finished.json`` appears once
the run has spent its budget. A run still training is read as it stands: its last metrics
line may be half written, and its latest evaluation stands in for the final one.
"""

from __future__ import annotations

import json
import os
import re
import tomllib
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.config import METHOD_DEFAULTS, ConfigError, config_from_dict, resolve_derived
from common.goal_graph import GoalGraph, novel_graph, parse_objects
from common.run_graph import evaluation_goals, run_graph

CONFIG_FILE = "config.toml"
METRICS_FILE = "metrics.jsonl"
FINISHED_FILE = "finished.json"

GROUP_BY = ("method", "name")
"""How runs are grouped into series: by ``run.method``, or by run name less its seed part
(``-s<seed>`` with the run's own seed, at the end or before a variant: ``ours-h1-s0-bf16``
-> ``ours-h1-bf16``)."""


class ReportError(ValueError):
    """A run folder that cannot be read, or inputs holding no run."""


@dataclass(frozen=True)
class EvalPoint:
    """One greedy evaluation: mean success and progress, and success per end goal."""

    env_steps: int
    success: float
    progress: float
    per_goal: dict[str, float]


@dataclass(frozen=True)
class TrainPoint:
    """Training figures of one metrics line (recent episodes, exploration included)."""

    env_steps: int
    success: float | None
    progress: float | None


@dataclass(frozen=True)
class RunRecord:
    """What a report needs of one run folder."""

    path: Path
    name: str
    method: str
    max_height: int
    seed: int
    budget: int  # run.env_steps, resolved
    objects: str  # run.objects: the novel objects of its goal graph
    eval_goals: tuple[str, ...]  # the goals it is evaluated on (common.run_graph)
    eval_every: int  # eval.every_env_steps (0 = only at the end)
    env_steps: int  # the most env steps any line reports
    finished: bool
    evals: tuple[EvalPoint, ...]  # by env steps, one per distinct env-step count
    training: tuple[TrainPoint, ...]
    final: EvalPoint | None  # the finished run's final evaluation, else the latest one

    def label(self, group_by: str = "method") -> str:
        """The series this run belongs to (see ``GROUP_BY``)."""
        if group_by == "method":
            return self.method
        if group_by == "name":
            seed_part = rf"[-_.]s(?:eed)?{self.seed}(?=$|-)"
            return re.sub(seed_part, "", self.name, count=1) or self.name
        raise ValueError(f"group_by must be one of {GROUP_BY}, got {group_by!r}")


def is_run_dir(path: Path) -> bool:
    """True when ``path`` holds a run's config and metrics."""
    return (path / CONFIG_FILE).is_file() and (path / METRICS_FILE).is_file()


def find_run_dirs(inputs: Sequence[Path]) -> list[Path]:
    """Run folders among ``inputs``: each is a run folder or searched recursively for them
    (not inside a run folder). Sorted and without repeats; ReportError when none."""
    found: set[Path] = set()
    for top in inputs:
        if not top.is_dir():
            raise ReportError(f"{top}: not a folder")
        if is_run_dir(top):
            found.add(top.resolve())
            continue
        for folder, subdirs, _ in os.walk(top):
            here = Path(folder)
            if is_run_dir(here):
                found.add(here.resolve())
                subdirs.clear()
            else:
                subdirs.sort()
    if not found:
        names = ", ".join(str(p) for p in inputs)
        raise ReportError(f"no run folder (with {CONFIG_FILE} and {METRICS_FILE}) in {names}")
    return sorted(found)


def load_runs(inputs: Sequence[Path]) -> list[RunRecord]:
    """Every run under ``inputs`` (see ``find_run_dirs``), loaded, in ``run_order``."""
    return sorted((load_run(p) for p in find_run_dirs(inputs)), key=run_order)


def load_run(path: Path) -> RunRecord:
    """Read one run folder as it stands now."""
    try:
        cfg = resolve_derived(config_from_dict(tomllib.loads((path / CONFIG_FILE).read_text())))
    except (ConfigError, tomllib.TOMLDecodeError) as exc:
        raise ReportError(f"{path / CONFIG_FILE}: {exc}") from None
    graph = run_graph(cfg)
    records = read_metrics(path / METRICS_FILE)
    evals: dict[int, EvalPoint] = {}
    training: list[TrainPoint] = []
    env_steps = 0
    for r in records:
        steps = r.get("env_steps")
        if not isinstance(steps, int):
            continue
        env_steps = max(env_steps, steps)
        event = r.get("event")
        if event == "eval":
            evals[steps] = _eval_point(steps, r)  # a repeat (after a resume) replaces
        elif event is None and "charts/success_rate" in r:
            training.append(TrainPoint(steps, r["charts/success_rate"], r.get("charts/progress")))
    summary = _finished_summary(path / FINISHED_FILE)
    finished = summary is not None and int(summary.get("env_steps", -1)) >= env_steps
    ordered = tuple(evals[s] for s in sorted(evals))
    final = ordered[-1] if ordered else None
    if finished and summary is not None and "eval/success" in summary:
        final = _eval_point(int(summary["env_steps"]), summary)
    return RunRecord(
        path=path,
        name=cfg.run.name,
        method=cfg.run.method,
        max_height=cfg.run.max_height,
        seed=cfg.run.seed,
        budget=cfg.run.env_steps,
        objects=cfg.run.objects,
        eval_goals=tuple(graph.name(g) for g in evaluation_goals(graph, cfg)),
        eval_every=cfg.eval.every_env_steps,
        env_steps=env_steps,
        finished=finished,
        evals=ordered,
        training=tuple(sorted(training, key=lambda t: t.env_steps)),
        final=final,
    )


def read_metrics(path: Path) -> list[dict[str, Any]]:
    """The JSON objects of a metrics file; a last line still being written is left out."""
    text = path.read_text()
    lines = text.split("\n")
    records = []
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            if number == len(lines):  # no newline yet: the writer is mid-line
                break
            raise ReportError(f"{path}:{number}: not a JSON line") from None
        if isinstance(record, dict):
            records.append(record)
    return records


def group_runs(runs: Iterable[RunRecord], group_by: str) -> dict[tuple[str, int], list[RunRecord]]:
    """Runs by (series label, max height), by height then label (methods in the order of
    ``METHOD_DEFAULTS``, ours first); runs in a group sorted by seed."""
    groups: dict[tuple[str, int], list[RunRecord]] = {}
    for run in runs:
        groups.setdefault((run.label(group_by), run.max_height), []).append(run)

    def order(key: tuple[str, int]) -> tuple[int, int, str]:
        label, h = key
        return h, _method_rank(label), label

    return {
        key: sorted(groups[key], key=lambda r: (r.seed, r.name))
        for key in sorted(groups, key=order)
    }


def run_order(run: RunRecord) -> tuple[int, int, str, int, str]:
    """Sort key of runs: max height, method (ours first), method name, seed, run name."""
    return run.max_height, _method_rank(run.method), run.method, run.seed, run.name


def _method_rank(label: str) -> int:
    methods = list(METHOD_DEFAULTS)
    return methods.index(label) if label in methods else len(methods)


def seeds_caption(seeds: Sequence[int]) -> str:
    """``2 seeds``, or ``4 runs, 2 seeds`` when some runs share a seed."""
    n, distinct = len(seeds), len(set(seeds))
    plural = "s" if distinct != 1 else ""
    return f"{n} seed{plural}" if n == distinct else f"{n} runs, {distinct} seed{plural}"


def _eval_point(steps: int, r: dict[str, Any]) -> EvalPoint:
    return EvalPoint(
        env_steps=steps,
        success=float(r["eval/success"]),
        progress=float(r["eval/progress"]),
        per_goal={str(k): float(v) for k, v in r.get("eval/per_goal", {}).items()},
    )


def _finished_summary(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ReportError(f"{path}: {exc}") from None
    return doc if isinstance(doc, dict) else None


def report_graph(runs: Iterable[RunRecord]) -> GoalGraph:
    """The goal graph every run's goals are named in: the paper's, extended with the
    novel objects of any run (an extension keeps every index)."""
    letters = {letter for r in runs for letter in parse_objects(r.objects)}
    return novel_graph(",".join(sorted(letters)))
