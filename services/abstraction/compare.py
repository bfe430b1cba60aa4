"""Several side-view classifiers scored on one set of pairs that none of them trained on.

Each classifier may be scored on the rows ``evaluation_mask`` gives it (held-out scenes of
its own data, the scenes beyond it in a longer run of its collection, or all of another
data set); the common pairs are the rows every one of them may be scored on. On them each
gets ``accuracy_report``'s accuracy, with its binomial standard error, overall and by the
reading's distance from a rule's boundary (keyed as ``margin_at_least`` is: "2 mm" holds
the pairs 2 mm or more from one), and by that boundary's rule (``per_rule``). Since the
pairs are the same, each classifier after the first is also set against the first pair by
pair: the pairs only one of the two gets right give the difference of their accuracies and
its paired standard error (McNemar's counts), far smaller than the two binomial errors
together when the two classifiers are right on mostly the same pairs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from common.goal_graph import GoalGraph
from services.abstraction.classifier import SideViewNet, predict
from services.abstraction.dataset import Pairs
from services.abstraction.evaluate import (
    accuracy_report,
    at_least_masks,
    check_rendering,
    classifier_views,
    evaluation_mask,
)

REPORTED = (
    "accuracy",
    "structure_accuracy",
    "flag_accuracy",
    "flagged",
    "unflagged",
    "unflagged_margin_at_least",
    "per_height",
    "per_rule",
)
"""``accuracy_report`` fields each classifier's entry keeps (with the margin fields)."""


@dataclass(frozen=True)
class Entrant:
    """A classifier to compare: its name (the checkpoint path), network and meta."""

    name: str
    model: SideViewNet
    meta: dict[str, Any]


def common_mask(
    pairs: Pairs, manifest: dict[str, Any], entrants: list[Entrant]
) -> tuple[np.ndarray, dict[str, str]]:
    """The rows no entrant trained on, and the split each one's rows were; ValueError for
    fewer than two entrants, a repeated name, data rendered unlike a classifier's, or no
    common row."""
    names = [e.name for e in entrants]
    if len(entrants) < 2 or len(set(names)) != len(names):
        raise ValueError(f"compare needs two or more distinct classifiers, got {names}")
    mask, splits = np.ones(len(pairs), dtype=np.bool_), {}
    for entrant in entrants:
        check_rendering(entrant.meta, manifest)
        rows, splits[entrant.name] = evaluation_mask(pairs, manifest, entrant.meta)
        mask &= rows
    if not mask.any():
        raise ValueError(
            "no pair of this data lies outside every classifier's training data: splits "
            + ", ".join(f"{n}: {s}" for n, s in splits.items())
        )
    return mask, splits


def standard_error(right: np.ndarray) -> float | None:
    """Binomial standard error of the accuracy of ``right`` (None for no pairs)."""
    if not right.size:
        return None
    p = float(right.mean())
    return round(math.sqrt(p * (1 - p) / right.size), 5)


def paired_difference(reference: np.ndarray, other: np.ndarray) -> dict[str, Any]:
    """``other``'s accuracy minus ``reference``'s on the same pairs, with its paired
    standard error and the counts of pairs only one of them gets right."""
    n = reference.size
    only_reference = int((reference & ~other).sum())
    only_other = int((other & ~reference).sum())
    diff = error = None
    if n:
        diff = (only_other - only_reference) / n
        variance = max((only_other + only_reference) / n - diff * diff, 0.0) / n
        diff, error = round(diff, 5), round(math.sqrt(variance), 5)
    return {
        "pairs": n,
        "difference": diff,
        "standard_error": error,
        "only_reference_right": only_reference,
        "only_this_right": only_other,
    }


def compare_classifiers(
    entrants: list[Entrant],
    graph: GoalGraph,
    pairs: Pairs,
    manifest: dict[str, Any],
    device: torch.device,
) -> dict[str, Any]:
    """The report of the module docstring, the first entrant the reference."""
    mask, splits = common_mask(pairs, manifest, entrants)
    scored = pairs.take(mask)
    images = torch.from_numpy(scored.images).to(device)
    subsets = {"all": np.ones(len(scored), dtype=np.bool_), **at_least_masks(scored.margins)}
    classifiers, rights = {}, {}
    for entrant in entrants:
        model = entrant.model.to(device)
        structures, flags = predict(model, classifier_views(images, model.views))
        right = (structures == scored.structures) & (flags == scored.flags)
        report = accuracy_report(graph, scored, structures, flags)
        classifiers[entrant.name] = {
            **{k: report[k] for k in REPORTED},
            "standard_error": standard_error(right),
            "per_margin": report["per_margin"],
            "margin_at_least": {
                label: {**rate, "standard_error": standard_error(right[subsets[label]])}
                for label, rate in report["margin_at_least"].items()
            },
        }
        rights[entrant.name] = right
    reference = entrants[0].name
    paired = {
        e.name: {
            label: paired_difference(rights[reference][rows], rights[e.name][rows])
            for label, rows in subsets.items()
        }
        for e in entrants[1:]
    }
    return {
        "pairs": len(scored),
        "flagged_pairs": int(scored.flags.sum()),
        "splits": splits,
        "reference": reference,
        "classifiers": classifiers,
        "paired_with_reference": paired,
    }
