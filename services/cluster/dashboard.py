"""The cluster's figures, scraped from every process's /metrics, as a rich view or one line.

``build_snapshot`` is pure: it turns the scraped pages (``common.metrics.scrape`` format,
grouped by role) into the figures the dashboard shows: the run's env steps, episodes and
per-goal success rates (end goals and subgoals) as replay counts them over the whole run
(so they never fall when actors leave), env steps/s (the actors' own gauges, summed),
replay fill, loss, updates/s, the learner's precision (with the rates it was chosen by)
and threads, weights version and policy lag, the latest greedy evaluation per goal,
actors alive and restarts. ``gspl up`` adds the machine's load (``with_load``), and the
view warns when it shows work beyond the cluster's own.
"""

from __future__ import annotations

import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field

from rich.console import Group, RenderableType
from rich.table import Table

from common.metrics import scrape

MAX_GOAL_ROWS = 12
"""Goals listed per kind in the rich view (the most attempted)."""
_SAMPLE = re.compile(r"(?P<name>[a-zA-Z_:][a-zA-Z0-9_:]*)(?:\{(?P<labels>.*)\})?")
_LABEL = re.compile(r'(\w+)="((?:[^"\\]|\\.)*)"')

Scrapes = Mapping[str, Sequence[Mapping[str, float]]]
"""Scraped pages by role: {"replay": [page], "learner": [page], "actor": [page, ...]}."""


def labelled(page: Mapping[str, float], name: str) -> Iterator[tuple[dict[str, str], float]]:
    """(labels, value) of every sample of metric ``name`` on a scraped page."""
    for key, value in page.items():
        m = _SAMPLE.fullmatch(key)
        if m is not None and m["name"] == name:
            yield dict(_LABEL.findall(m["labels"] or "")), value


@dataclass(frozen=True)
class GoalRate:
    """Attempts and successes at one goal, summed over actors."""

    goal: str
    kind: str
    attempts: float
    successes: float

    @property
    def rate(self) -> float:
        """Success rate (0 when never attempted)."""
        return self.successes / self.attempts if self.attempts else 0.0


@dataclass(frozen=True)
class Snapshot:
    """The figures of one scrape of the whole cluster (None: the process did not answer)."""

    actors_alive: int
    actors_target: int
    restarts: int
    env_steps: float
    env_steps_per_s: float
    episodes: float
    replay_episodes: float | None
    replay_steps: float | None
    replay_capacity: int
    samples_per_insert: float | None
    updates: float | None
    updates_per_s: float | None
    loss: float | None
    weights_version: float | None
    policy_lag: float | None
    goals: list[GoalRate] = field(default_factory=list)
    eval_env_steps: float | None = None
    eval_success: dict[str, float] = field(default_factory=dict)
    precision: str | None = None
    precision_rates: dict[str, float] = field(default_factory=dict)
    learner_threads: float | None = None
    load_warning: str | None = None

    @property
    def precision_text(self) -> str:
        """``bf16 (fp32 5.3/s, bf16 9.3/s)``, or ``-`` before the learner answers."""
        if self.precision is None:
            return "-"
        rates = ", ".join(f"{p} {r:.2f}/s" for p, r in sorted(self.precision_rates.items()))
        return f"{self.precision} ({rates})" if rates else self.precision

    @property
    def replay_fill(self) -> float | None:
        """Stored episodes over capacity."""
        if self.replay_episodes is None:
            return None
        return self.replay_episodes / max(self.replay_capacity, 1)

    def success_rate(self, kind: str) -> float | None:
        """Overall success rate of one goal kind (None before any attempt)."""
        tried = [g for g in self.goals if g.kind == kind]
        attempts = sum(g.attempts for g in tried)
        return sum(g.successes for g in tried) / attempts if attempts else None


def _first(pages: Sequence[Mapping[str, float]], name: str) -> float | None:
    for page in pages:
        if name in page:
            return page[name]
    return None


def build_snapshot(
    scrapes: Scrapes, actors_target: int, restarts: int, replay_capacity: int
) -> Snapshot:
    """The dashboard figures from scraped pages (see the module docstring)."""
    actors = list(scrapes.get("actor", ()))
    replay, learner = scrapes.get("replay", ()), scrapes.get("learner", ())
    totals: dict[tuple[str, str], list[float]] = {}
    for page in replay[:1]:
        for index, metric in enumerate(
            ("gspl_replay_run_goal_attempts", "gspl_replay_run_goal_successes")
        ):
            for labels, value in labelled(page, metric):
                key = (labels.get("goal", "?"), labels.get("kind", "?"))
                totals.setdefault(key, [0.0, 0.0])[index] += value
    lags = [page["gspl_actor_policy_lag"] for page in actors if "gspl_actor_policy_lag" in page]
    evals = {
        labels.get("goal", "?"): value
        for page in learner[:1]
        for labels, value in labelled(page, "gspl_eval_success")
    }
    eval_steps = _first(learner, "gspl_eval_env_steps")
    chosen = [
        labels.get("precision", "?")
        for page in learner[:1]
        for labels, value in labelled(page, "gspl_learner_precision")
        if value == 1
    ]
    rates = {
        labels.get("precision", "?"): value
        for page in learner[:1]
        for labels, value in labelled(page, "gspl_learner_precision_updates_per_s")
    }
    return Snapshot(
        actors_alive=len(actors),
        actors_target=actors_target,
        restarts=restarts,
        env_steps=_first(replay, "gspl_replay_run_env_steps") or 0.0,
        env_steps_per_s=sum(p.get("gspl_actor_env_steps_per_s", 0.0) for p in actors),
        episodes=_first(replay, "gspl_replay_run_episodes") or 0.0,
        replay_episodes=_first(replay, "gspl_replay_episodes"),
        replay_steps=_first(replay, "gspl_replay_steps"),
        replay_capacity=replay_capacity,
        samples_per_insert=_first(replay, "gspl_replay_samples_per_insert"),
        updates=_first(learner, "gspl_learner_updates_total"),
        updates_per_s=_first(learner, "gspl_learner_updates_per_s"),
        loss=_first(learner, "gspl_learner_loss"),
        weights_version=_first(learner, "gspl_learner_weights_version"),
        policy_lag=max(lags) if lags else None,
        goals=sorted(
            (GoalRate(goal, kind, a, s) for (goal, kind), (a, s) in totals.items()),
            key=lambda g: (g.kind, g.goal),
        ),
        eval_env_steps=eval_steps if evals else None,
        eval_success=evals,
        precision=chosen[0] if chosen else None,
        precision_rates=rates,
        learner_threads=_first(learner, "gspl_learner_threads"),
    )


def scrape_pages(urls_by_role: Mapping[str, Sequence[str]], timeout: float = 1.0) -> Scrapes:
    """Scrape every URL; a process that does not answer is left out of its role's list."""
    pages: dict[str, list[dict[str, float]]] = {}
    for role, urls in urls_by_role.items():
        pages[role] = []
        for url in urls:
            try:
                pages[role].append(scrape(url, timeout=timeout))
            except (OSError, ValueError):
                continue
    return pages


def _num(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:,.{digits}f}"


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}%"


def summary_line(s: Snapshot, elapsed_s: float) -> str:
    """One line for ``--no-tui``."""
    return (
        f"[{elapsed_s:6.0f}s] actors {s.actors_alive}/{s.actors_target} "
        f"restarts {s.restarts} | env {_num(s.env_steps, 0)} steps {_num(s.env_steps_per_s)}/s "
        f"eps {_num(s.episodes, 0)} | replay {_num(s.replay_episodes, 0)} ep "
        f"{_num(s.replay_steps, 0)} st ({_pct(s.replay_fill)}) spi {_num(s.samples_per_insert)} "
        f"| learner {_num(s.updates, 0)} upd {_num(s.updates_per_s)}/s "
        f"{s.precision_text} x{_num(s.learner_threads, 0)} "
        f"loss {_num(s.loss, 4)} v{_num(s.weights_version, 0)} lag {_num(s.policy_lag, 0)} "
        f"| success end {_pct(s.success_rate('end_goal'))} sub {_pct(s.success_rate('subgoal'))}"
        f" | eval {_pct(s.eval_success.get('all'))} at {_num(s.eval_env_steps, 0)}"
        + (f" | warning: {s.load_warning}" if s.load_warning else "")
    )


def render(s: Snapshot, run: str, elapsed_s: float) -> RenderableType:
    """The live dashboard: cluster figures, then per-goal success rates."""
    figures = Table(title=f"gspl cluster {run!r}  {elapsed_s:.0f} s", show_header=False)
    figures.add_column("figure", style="bold")
    figures.add_column("value", justify="right")
    rows = [
        ("actors alive", f"{s.actors_alive} / {s.actors_target}"),
        ("restarts", str(s.restarts)),
        ("env steps/s", _num(s.env_steps_per_s)),
        ("env steps", _num(s.env_steps, 0)),
        ("episodes", _num(s.episodes, 0)),
        ("replay fill", f"{_num(s.replay_episodes, 0)} episodes ({_pct(s.replay_fill)})"),
        ("replay steps", _num(s.replay_steps, 0)),
        ("samples/insert", _num(s.samples_per_insert, 2)),
        ("updates/s", _num(s.updates_per_s, 2)),
        ("precision", s.precision_text),
        ("learner threads", _num(s.learner_threads, 0)),
        ("updates", _num(s.updates, 0)),
        ("loss", _num(s.loss, 5)),
        ("weights version", _num(s.weights_version, 0)),
        ("policy lag (max)", _num(s.policy_lag, 0)),
    ]
    for name, value in rows:
        figures.add_row(name, value)
    parts: list[RenderableType] = [figures]
    if s.load_warning:
        parts.append(f"[bold yellow]warning:[/] {s.load_warning}")
    if s.eval_success:
        table = Table(title=f"greedy evaluation at {_num(s.eval_env_steps, 0)} env steps")
        table.add_column("goal")
        table.add_column("success", justify="right")
        for goal in sorted(s.eval_success, key=lambda g: (g != "all", g)):
            table.add_row(goal, _pct(s.eval_success[goal]))
        parts.append(table)
    for kind, title in (("end_goal", "end goals"), ("subgoal", "subgoals")):
        goals = sorted((g for g in s.goals if g.kind == kind), key=lambda g: -g.attempts)
        if not goals:
            continue
        hidden = len(goals) - MAX_GOAL_ROWS
        table = Table(title=f"{title}: success {_pct(s.success_rate(kind))}")
        for column in ("goal", "attempts", "successes", "rate"):
            table.add_column(column, justify="left" if column == "goal" else "right")
        for g in goals[:MAX_GOAL_ROWS]:
            table.add_row(g.goal, f"{g.attempts:.0f}", f"{g.successes:.0f}", _pct(g.rate))
        if hidden > 0:
            table.caption = f"{hidden} more not shown"
        parts.append(table)
    return Group(*parts)
