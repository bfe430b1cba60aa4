"""What a grid costs: env steps, learner updates and hours per cell, at measured rates.

Rates are kept by what sets them: learner updates/s by (model width, precision, batch size,
device), the env steps/s of one acting process by (model width, simulators, max height,
settle steps, torch threads). Per cell::

    learner_s = env_steps * updates_per_env_step / updates_per_s
    acting_s  = env_steps / (env_steps_per_s * actors)
    train_s   = learner_s + acting_s        runner local: actor and learner take turns
              = max(learner_s, acting_s)    runner cluster: they run side by side
    eval_s    = evaluation env steps / env_steps_per_s

The bound is whichever of learner_s and acting_s is larger. Evaluation env steps are
counted at a correct build's length (a pick and a place per block) for every goal the run
is evaluated on (``common.run_graph.evaluation_goals``), ``eval.trials`` times, once per
``eval.every_env_steps`` below the budget and once at the end: a lower bound, since a
failed episode runs longer. The cluster evaluates in the learner's process beside
training, so there it is an upper bound on the time it adds.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from common.config import Config
from common.hardware import device_type
from common.run_graph import evaluation_goals, run_graph
from services.experiment.grid import Cell, Experiment

HOUR_S = 3600.0


class RatesError(ValueError):
    """A rates file that cannot be read or lacks a rate the grid needs."""


def learner_key(cfg: Config) -> str:
    """What sets the learner's update rate."""
    device = device_type(cfg.run.device)
    return (
        f"width={cfg.model.width:g} precision={cfg.learner.precision} "
        f"batch={cfg.learner.batch_size} device={device}"
    )


def acting_threads(cfg: Config, runner: str) -> int:
    """Torch threads of an acting process: one per cluster actor, the run's in process
    (0 = every core, which `gspl train` takes)."""
    return 1 if runner == "cluster" else cfg.run.torch_threads


def acting_key(cfg: Config, runner: str) -> str:
    """What sets one acting process's env-step rate."""
    return (
        f"width={cfg.model.width:g} envs={cfg.env.num_envs} height={cfg.run.max_height} "
        f"settle={cfg.env.settle_steps} threads={acting_threads(cfg, runner)}"
    )


@dataclass
class Rates:
    """Measured rates by key (see ``learner_key`` and ``acting_key``)."""

    updates_per_s: dict[str, float] = field(default_factory=dict)
    env_steps_per_s: dict[str, float] = field(default_factory=dict)

    @classmethod
    def load(cls, path: Path) -> Rates:
        """Rates saved by ``save`` (``--save-rates``)."""
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:
            raise RatesError(f"cannot read rates file {path}: {exc}") from None
        if not isinstance(doc, dict) or set(doc) != {"updates_per_s", "env_steps_per_s"}:
            raise RatesError(f"{path}: expected the keys updates_per_s and env_steps_per_s")
        rates = cls()
        for kind in ("updates_per_s", "env_steps_per_s"):
            table = doc[kind]
            bad = not isinstance(table, dict) or any(
                isinstance(v, bool) or not isinstance(v, int | float) or not v > 0
                for v in table.values()
            )
            if bad:
                raise RatesError(f"{path}: {kind} must map keys to positive numbers")
            getattr(rates, kind).update({k: float(v) for k, v in table.items()})
        return rates

    def save(self, path: Path) -> None:
        """Write the rates as JSON."""
        path.write_text(json.dumps(asdict(self), indent=2, sort_keys=True) + "\n")

    def missing(self, experiment: Experiment) -> tuple[dict[str, Config], dict[str, Config]]:
        """The rates the grid needs and lacks: (learner key -> a config, acting key -> a
        config), each config one of the cells that needs it."""
        learner: dict[str, Config] = {}
        acting: dict[str, Config] = {}
        for cell in experiment.cells:
            key = learner_key(cell.cfg)
            if key not in self.updates_per_s:
                learner.setdefault(key, cell.cfg)
            key = acting_key(cell.cfg, experiment.runner)
            if key not in self.env_steps_per_s:
                acting.setdefault(key, cell.cfg)
        return learner, acting


@dataclass(frozen=True)
class CellCost:
    """The cost of one cell."""

    cell: str
    env_steps: int
    updates: float
    updates_per_s: float
    env_steps_per_s: float  # of one acting process
    actors: int  # acting processes side by side (1 in process)
    learner_h: float
    acting_h: float
    eval_env_steps: int
    eval_h: float
    hours: float
    bound: str  # learner | acting


@dataclass(frozen=True)
class GridCost:
    """Every cell's cost and the totals (cells run one after another)."""

    runner: str
    cells: tuple[CellCost, ...]

    @property
    def env_steps(self) -> int:
        return sum(c.env_steps for c in self.cells)

    @property
    def updates(self) -> float:
        return sum(c.updates for c in self.cells)

    @property
    def eval_env_steps(self) -> int:
        return sum(c.eval_env_steps for c in self.cells)

    @property
    def hours(self) -> float:
        return sum(c.hours for c in self.cells)

    def to_json(self) -> dict[str, Any]:
        """The cost as a JSON-ready dict."""
        return {
            "runner": self.runner,
            "cells": [asdict(c) for c in self.cells],
            "total": {
                "cells": len(self.cells),
                "env_steps": self.env_steps,
                "updates": self.updates,
                "eval_env_steps": self.eval_env_steps,
                "hours": self.hours,
            },
        }


def eval_env_steps(cfg: Config) -> int:
    """Env steps of a run's evaluations over its evaluation goals (Λ_h's end goals, or its
    ``run.goal_set``), at a correct build's length (see the module)."""
    graph = run_graph(cfg)
    per_trial = sum(2 * graph.num_blocks(g) for g in evaluation_goals(graph, cfg))
    every = cfg.eval.every_env_steps
    evaluations = 1 + ((cfg.run.env_steps - 1) // every if every else 0)
    return evaluations * cfg.eval.trials * per_trial


def cell_cost(cell: Cell, runner: str, rates: Rates) -> CellCost:
    """The cost of ``cell`` at ``rates``; raises RatesError when one is missing."""
    lkey, akey = learner_key(cell.cfg), acting_key(cell.cfg, runner)
    if lkey not in rates.updates_per_s or akey not in rates.env_steps_per_s:
        raise RatesError(f"cell {cell.name!r}: no rate for {lkey!r} or {akey!r}")
    ups, eps = rates.updates_per_s[lkey], rates.env_steps_per_s[akey]
    actors = cell.cfg.cluster.actors if runner == "cluster" else 1
    learner_s = cell.updates / ups
    acting_s = cell.env_steps / (eps * actors)
    train_s = max(learner_s, acting_s) if runner == "cluster" else learner_s + acting_s
    evals = eval_env_steps(cell.cfg)
    eval_s = evals / eps
    return CellCost(
        cell=cell.name,
        env_steps=cell.env_steps,
        updates=cell.updates,
        updates_per_s=ups,
        env_steps_per_s=eps,
        actors=actors,
        learner_h=learner_s / HOUR_S,
        acting_h=acting_s / HOUR_S,
        eval_env_steps=evals,
        eval_h=eval_s / HOUR_S,
        hours=(train_s + eval_s) / HOUR_S,
        bound="learner" if learner_s >= acting_s else "acting",
    )


def grid_cost(experiment: Experiment, rates: Rates) -> GridCost:
    """The cost of every cell of ``experiment``."""
    cells = tuple(cell_cost(c, experiment.runner, rates) for c in experiment.cells)
    return GridCost(experiment.runner, cells)
