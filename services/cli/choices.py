"""The default preset and the help texts that list an option's choices, built from the
registries that define them (presets, methods, goal sets, novel objects, policies), so
that a new entry shows in every command's help."""

from __future__ import annotations

from collections.abc import Iterable

from common.config import EVAL_POLICIES, METHOD_DEFAULTS, available_presets
from common.goal_graph import NOVEL_OBJECTS
from common.goal_sets import NAMED_GOAL_SETS
from common.precision import PRECISIONS

DEFAULT_PRESET = "cpu"
"""The preset of every command's ``--preset`` (``make up``'s too): a run for 2 CPU cores."""


def one_of(names: Iterable[str]) -> str:
    """``a | b | c``."""
    return " | ".join(names)


PRESET_HELP = f"Preset: {one_of(available_presets())}."
METHOD_HELP = f"Training method (run.method): {one_of(METHOD_DEFAULTS)}."
GOAL_SET_HELP = (
    "Goal set: all | h<N> (goals up to height N) | end<N> (end goals of Λ_N) | novel<N>"
    f" (goals up to height N with a novel object) | {one_of(NAMED_GOAL_SETS)}"
    " | structure names separated by ';' (e.g. 'c_c,_b_;_b_,_r_')."
)
OBJECTS_HELP = "Extend the graph with novel objects, a comma list: " + ", ".join(
    f"{letter} ({layers[0].block.replace('_', ' ')})" for letter, layers in NOVEL_OBJECTS.items()
)
NOVEL_HELP = (
    f"Extend the graph with every novel object (the same as --objects {','.join(NOVEL_OBJECTS)})."
)
POLICY_HELP = f"Evaluation policy (eval.policy): {one_of(EVAL_POLICIES)}."


def precisions_help(what: str) -> str:
    """Help of a comma-separated list of ``what`` precisions."""
    return f"Comma-separated {what} precisions: {', '.join(PRECISIONS)}."
