"""Training methods, one module each, registered by the name ``run.method`` takes.

Adding a method: write a module with a ``services.methods.base.Method`` subclass, list
it in ``METHOD_CLASSES`` below and give its name, discount and relabelling probability in
``common.config.METHOD_DEFAULTS``.
"""

from __future__ import annotations

from common.config import Config
from common.goal_graph import GoalGraph
from services.methods.base import (
    ActingRule,
    GoalSampler,
    Method,
    SubgoalSource,
    training_goals,
)
from services.methods.curriculum import Curriculum
from services.methods.hdqn import Hdqn
from services.methods.her import Her
from services.methods.neighbor import Neighbor
from services.methods.ours import Ours
from services.methods.shaped import Shaped
from services.methods.uvfa import Uvfa

METHOD_CLASSES: dict[str, type[Method]] = {
    cls.name: cls for cls in (Ours, Uvfa, Her, Neighbor, Shaped, Curriculum, Hdqn)
}

__all__ = [
    "ActingRule",
    "GoalSampler",
    "Method",
    "SubgoalSource",
    "acting_rule",
    "build_method",
    "training_goals",
]


def method_class(name: str) -> type[Method]:
    """The class of method ``name``; raises ValueError naming the known ones."""
    try:
        return METHOD_CLASSES[name]
    except KeyError:
        known = ", ".join(sorted(METHOD_CLASSES))
        raise ValueError(f"unknown method {name!r} (known: {known})") from None


def acting_rule(name: str) -> ActingRule:
    """How episodes of method ``name`` run."""
    return method_class(name).acting


def build_method(graph: GoalGraph, cfg: Config) -> Method:
    """The run's method (``run.method``) over ``graph``, with its relabelling probability."""
    return method_class(cfg.run.method).from_config(graph, cfg)
