"""Learning curves (the paper's Fig. (b)): evaluation success and progress against env
steps, mean over seeds with a ± 1 std band, one column per max height.

Seeds evaluate at slightly different env steps (2501 on one, 2503 on another), so the
evaluations of a group are aligned first: sorted by env steps, they are cut into bins no
wider than half the configured ``eval.every_env_steps`` (a twentieth of the budget when
runs evaluate only at the end). A bin takes at most one evaluation per run and sits at
the mean env steps of what it holds.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from matplotlib.axes import Axes
from matplotlib.figure import Figure
from matplotlib.ticker import FuncFormatter

from services.report.runs import EvalPoint, RunRecord, group_runs, seeds_caption
from services.report.stats import MeanStd, mean_std

METRICS = ("success", "progress")
"""The figures plotted, top row then bottom row."""


@dataclass(frozen=True)
class CurvePoint:
    """The runs' evaluations aligned at one point of the curve."""

    env_steps: int  # mean env steps of the evaluations here
    success: MeanStd
    progress: MeanStd


@dataclass(frozen=True)
class Curve:
    """One series (method, or run name) at one max height, over its seeds."""

    label: str
    max_height: int
    runs: tuple[str, ...]
    seeds: tuple[int, ...]  # of the runs, in the same order
    points: tuple[CurvePoint, ...]

    def as_dict(self) -> dict[str, object]:
        """Plain data for JSON."""
        return {
            "label": self.label,
            "max_height": self.max_height,
            "runs": list(self.runs),
            "seeds": list(self.seeds),
            "points": [
                {
                    "env_steps": p.env_steps,
                    "success": p.success.as_dict(),
                    "progress": p.progress.as_dict(),
                }
                for p in self.points
            ],
        }


def alignment_tolerance(runs: Sequence[RunRecord]) -> int:
    """Widest env-step gap between evaluations aligned into one point."""
    everies = [r.eval_every for r in runs if r.eval_every > 0]
    if everies:
        return max(1, min(everies) // 2)
    return max(1, max(r.budget for r in runs) // 20)


def align(runs: Sequence[RunRecord]) -> list[dict[int, EvalPoint]]:
    """The runs' evaluations in bins (see the module docstring): {run position: point}."""
    tolerance = alignment_tolerance(runs)
    items = sorted(
        ((p, i) for i, r in enumerate(runs) for p in r.evals), key=lambda t: (t[0].env_steps, t[1])
    )
    bins: list[dict[int, EvalPoint]] = []
    start = 0
    for point, i in items:
        if not bins or point.env_steps - start > tolerance:
            bins.append({})
            start = point.env_steps
        bins[-1][i] = point  # a run's later evaluation in the same bin replaces its earlier
    return bins


def curve(label: str, max_height: int, runs: Sequence[RunRecord]) -> Curve:
    """The aligned mean ± std curve of ``runs``."""
    points = []
    for bin_ in align(runs):
        evals = list(bin_.values())
        steps = sum(p.env_steps for p in evals) / len(evals)
        points.append(
            CurvePoint(
                env_steps=round(steps),
                success=mean_std([p.success for p in evals]),
                progress=mean_std([p.progress for p in evals]),
            )
        )
    names, seeds = tuple(r.name for r in runs), tuple(r.seed for r in runs)
    return Curve(label, max_height, names, seeds, tuple(points))


def learning_curves(runs: Sequence[RunRecord], group_by: str = "method") -> list[Curve]:
    """One curve per (series, max height), sorted by max height then label."""
    return [curve(label, h, group) for (label, h), group in group_runs(runs, group_by).items()]


def series_colors(labels: Sequence[str]) -> dict[str, str]:
    """A stable colour per series label (sorted), shared by every figure."""
    palette = [f"C{i}" for i in range(10)]
    return {label: palette[i % 10] for i, label in enumerate(sorted(set(labels)))}


def _panel(ax: Axes, title: str, ylabel: str, bottom: bool) -> None:
    ax.set_title(title)
    ax.set_ylim(-0.02, 1.02)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.xaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v / 1000:g}k" if v else "0"))
    if bottom:
        ax.set_xlabel("env steps")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="lower right", fontsize="small")


def _grid(columns: int) -> tuple[Figure, list[list[Axes]]]:
    fig = Figure(figsize=(5.2 * columns, 7.5), layout="constrained")
    return fig, fig.subplots(2, columns, squeeze=False, sharex="col")


def plot_learning_curves(curves: Sequence[Curve], path: Path) -> Path:
    """Write the learning-curve figure: success (top) and progress (bottom) per height."""
    heights = sorted({c.max_height for c in curves})
    colors = series_colors([c.label for c in curves])
    fig, axes = _grid(len(heights))
    for col, h in enumerate(heights):
        here = [c for c in curves if c.max_height == h and c.points]
        for row, key in enumerate(METRICS):
            ax = axes[row][col]
            for c in here:
                x = [p.env_steps for p in c.points]
                stats = [getattr(p, key) for p in c.points]
                color = colors[c.label]
                label = f"{c.label} ({seeds_caption(c.seeds)})"
                ax.plot(x, [s.mean for s in stats], marker="o", ms=3, color=color, label=label)
                low = [max(0.0, s.mean - s.std) for s in stats]
                high = [min(1.0, s.mean + s.std) for s in stats]
                ax.fill_between(x, low, high, color=color, alpha=0.2, linewidth=0)
                partial = [
                    (xi, si.mean) for xi, si in zip(x, stats, strict=True) if si.n < len(c.runs)
                ]
                if partial:  # points some runs have not reached (yet): hollow, white inside
                    px, py = zip(*partial, strict=True)
                    ax.scatter(px, py, s=30, facecolors="white", edgecolors=color, zorder=3)
            if not here:
                ax.text(
                    0.5,
                    0.5,
                    "no evaluation yet",
                    ha="center",
                    va="center",
                    transform=ax.transAxes,
                    color="grey",
                )
            _panel(ax, f"Λ{h}: evaluation {key}", f"greedy {key}", row == 1)
    fig.suptitle(
        "Learning curves: mean over seeds, band ± 1 std (population)\n"
        "hollow points: not every run has reached them"
    )
    fig.savefig(path, dpi=110)
    return path


def plot_training(runs: Sequence[RunRecord], path: Path, group_by: str = "method") -> Path:
    """Write the training figure: each run's recent-episode success and progress
    (exploration included) against env steps, per max height."""
    heights = sorted({r.max_height for r in runs})
    colors = series_colors([r.label(group_by) for r in runs])
    styles = ["-", "--", ":", "-."]
    fig, axes = _grid(len(heights))
    for col, h in enumerate(heights):
        here = [r for r in runs if r.max_height == h]
        for row, key in enumerate(METRICS):
            ax = axes[row][col]
            for i, r in enumerate(here):
                points = [(t.env_steps, getattr(t, key)) for t in r.training]
                points = [(x, y) for x, y in points if y is not None]
                if points:
                    status = "finished" if r.finished else "training"
                    ax.plot(
                        *zip(*points, strict=True),
                        color=colors[r.label(group_by)],
                        linestyle=styles[i % len(styles)],
                        linewidth=1,
                        label=f"{r.name} ({status})",
                    )
            _panel(ax, f"Λ{h}: training {key} (recent episodes)", key, row == 1)
    fig.suptitle("Training episodes, per run (epsilon-greedy)")
    fig.savefig(path, dpi=110)
    return path
