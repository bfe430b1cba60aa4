"""Accuracy of a side-view classifier: overall, per height, per structure, by the reading's
distance from a rule's boundary and by the rule that distance comes from, and the
confusions.

A pair is right when the predicted structure and flag are both the privileged ones.
On the data a classifier was trained on (same manifest fingerprint) only the held-out
scenes are scored. On a longer run of its collection (the same graph, seed, height, source
and settings: the same sequence of scenes) only the scenes beyond the training data's
are, which the classifier never saw (``unseen scenes``).
On any other data folder every pair is. With ``noise`` the images get
the training augmentation (Perlin noise, then blur), seeded, before prediction. A one-view
classifier scored on data with the cross view reads their side views, which are the images
of the same collection without it. Names of flagged states end in ``*``.
"""

from __future__ import annotations

import itertools
import json
from collections import Counter
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import torch

from common.augment import augment
from common.goal_graph import GoalGraph
from services.abstraction.classifier import SideViewNet, predict
from services.abstraction.dataset import (
    Pairs,
    image_views,
    scene_end,
    side_supersample,
)
from services.abstraction.train import held_out_mask, same_collection, trained_on
from services.blocks.abstraction import RULES

TOP_CONFUSIONS = 10
MARGIN_EDGES_MM = (0.5, 1.0, 2.0, 5.0)
"""Bins of ``per_margin``: 0-0.5, 0.5-1, 1-2, 2-5 and 5+ mm from a rule's boundary."""
NEAR_MM = 2.0
"""``per_rule`` also scores the pairs within this distance of their rule's boundary."""


def recorded_split(meta: dict[str, Any]) -> tuple[float, int]:
    """The held-out fraction and seed a checkpoint's ``meta`` records its training split
    with; ValueError naming the field when either is missing or out of range."""
    options = meta.get("options")
    held_out = options.get("held_out") if isinstance(options, dict) else None
    seed = options.get("seed") if isinstance(options, dict) else None
    if type(held_out) not in (int, float) or not 0 <= held_out < 1:
        raise ValueError(f"the classifier's options record held_out {held_out!r}, not in [0, 1)")
    if type(seed) is not int or seed < 0:
        raise ValueError(f"the classifier's options record seed {seed!r}, not an int >= 0")
    return float(held_out), seed


def evaluation_mask(
    pairs: Pairs, manifest: dict[str, Any], meta: dict[str, Any]
) -> tuple[np.ndarray, str]:
    """The rows to score and which they are: ``held-out`` scenes of the training data;
    ``unseen scenes`` of a longer run of the same collection, those from the first scene
    id the training data did not have; or ``all`` for another data set. ValueError for a
    run of the training data's collection with no scene beyond it, or a checkpoint whose
    record of its split is malformed."""
    recorded = meta.get("data")
    if trained_on(recorded, manifest):
        held_out, seed = recorded_split(meta)
        return held_out_mask(pairs.scenes, held_out, seed), "held-out"
    if same_collection(recorded, manifest):
        seen = scene_end(recorded)
        if type(seen) is not int or seen < 0:
            raise ValueError(f"the classifier's data record has scene end {seen!r}, not a count")
        unseen = pairs.scenes >= seen
        if not unseen.any():
            raise ValueError(
                f"no scene of this data lies beyond the classifier's training data, whose"
                f" scene ids end below {seen} (the same collection, seed {recorded['seed']},"
                f" run for {manifest.get('scenes')} scenes, ids below"
                f" {scene_end(manifest)}): score it on its"
                " training data, or collect more pairs or with another seed"
            )
        return unseen, "unseen scenes"
    return np.ones(len(pairs), dtype=np.bool_), "all"


def evaluation_pairs(
    pairs: Pairs, manifest: dict[str, Any], meta: dict[str, Any]
) -> tuple[Pairs, str]:
    """The pairs of ``evaluation_mask`` and which they are (``pairs`` itself, not a copy,
    when that is all of them)."""
    mask, split = evaluation_mask(pairs, manifest, meta)
    return (pairs if mask.all() else pairs.take(mask)), split


def check_rendering(meta: dict[str, Any], manifest: dict[str, Any]) -> None:
    """ValueError when the data's side views were rendered with another number of rays than
    the classifier's (checkpoint ``meta``), or lack the cross view it reads (a one-view
    classifier reads the side view of two-view data: ``classifier_views``)."""
    trained, data = side_supersample(meta), side_supersample(manifest)
    if trained != data:
        raise ValueError(
            f"the classifier was trained on side views of {trained} rays per pixel side, the"
            f" data has {data}"
        )
    if image_views(meta) > image_views(manifest):
        raise ValueError(
            "the classifier reads the side and cross views, the data has no cross view"
        )


def classifier_views(images: torch.Tensor, views: int) -> torch.Tensor:
    """The stored images a classifier of ``views`` views reads: all of them, or the side view
    alone (a view, not a copy) of two-view images for a one-view classifier."""
    if views == 1 and images.dim() == 4:
        return images[:, 0]
    return images


def state_name(graph: GoalGraph, structure: int, flag: bool) -> str:
    """A structure's name, with ``*`` when flagged."""
    return graph.name(int(structure)) + ("*" if flag else "")


def _rate(right: np.ndarray) -> dict[str, Any]:
    return {
        "pairs": int(right.size),
        "accuracy": round(float(right.mean()), 4) if right.size else None,
    }


def margin_bins(mm: np.ndarray, edges: tuple[float, ...]) -> Iterator[tuple[str, np.ndarray]]:
    """(label, row mask) of each bin between consecutive ``edges`` (mm); a last edge of inf
    makes an open bin that holds inf margins too."""
    for lo, hi in itertools.pairwise(edges):
        if np.isfinite(hi):
            yield f"{lo:g}-{hi:g} mm", (mm >= lo) & (mm < hi)
        else:
            yield f"{lo:g}+ mm", mm >= lo


def margin_report(right: np.ndarray, pairs: Pairs) -> dict[str, Any]:
    """Accuracy by the reading's distance from a rule's boundary (``Pairs.margins``), in
    ``MARGIN_EDGES_MM`` bins and at or above each edge (both empty for no pairs)."""
    if not len(pairs):
        return {"per_margin": {}, "margin_at_least": {}}
    bins = {
        label: {**_rate(right[rows]), "flagged": int(pairs.flags[rows].sum())}
        for label, rows in margin_bins(pairs.margins * 1000.0, (0.0, *MARGIN_EDGES_MM, np.inf))
    }
    return {"per_margin": bins, "margin_at_least": margin_at_least(right, pairs.margins)}


def at_least_masks(margins_m: np.ndarray) -> dict[str, np.ndarray]:
    """Row masks of the pairs at or beyond each ``MARGIN_EDGES_MM`` edge from a rule's
    boundary, labelled "E mm"; empty for no pairs."""
    mm = margins_m * 1000.0
    if not mm.size:
        return {}
    return {f"{e:g} mm": mm >= e for e in MARGIN_EDGES_MM}


def margin_at_least(right: np.ndarray, margins_m: np.ndarray) -> dict[str, Any]:
    """Accuracy over each of ``at_least_masks``."""
    return {label: _rate(right[rows]) for label, rows in at_least_masks(margins_m).items()}


def rule_report(right: np.ndarray, pairs: Pairs) -> dict[str, Any]:
    """Accuracy by the rule whose boundary each reading is nearest (``Pairs.rules``), over
    all its pairs and (``near``) those within ``NEAR_MM``; a rule no pair is nearest is left
    out."""
    near = pairs.margins * 1000.0 < NEAR_MM
    return {
        rule: {**_rate(right[rows]), "near": _rate(right[rows & near])}
        for i, rule in enumerate(RULES)
        if (rows := pairs.rules == i).any()
    }


def accuracy_report(
    graph: GoalGraph, pairs: Pairs, structures: np.ndarray, flags: np.ndarray
) -> dict[str, Any]:
    """The figures of the module docstring for predictions ``structures``, ``flags``."""
    right = (structures == pairs.structures) & (flags == pairs.flags)
    clear = ~pairs.flags
    heights = graph.height_table[pairs.structures]
    confusions = Counter(
        (state_name(graph, ts, tf), state_name(graph, ps, pf))
        for ts, tf, ps, pf in zip(pairs.structures, pairs.flags, structures, flags, strict=True)
        if ts != ps or tf != pf
    )
    return {
        "pairs": len(pairs),
        "accuracy": _rate(right)["accuracy"],
        "structure_accuracy": _rate(structures == pairs.structures)["accuracy"],
        "flag_accuracy": _rate(flags == pairs.flags)["accuracy"],
        "flagged": _rate(right[pairs.flags]),
        "unflagged": _rate(right[clear]),
        "unflagged_margin_at_least": margin_at_least(right[clear], pairs.margins[clear]),
        "per_height": {str(h): _rate(right[heights == h]) for h in np.unique(heights)},
        "per_structure": {
            graph.name(int(s)): _rate(right[pairs.structures == s])
            for s in np.unique(pairs.structures)
        },
        **margin_report(right, pairs),
        "per_rule": rule_report(right, pairs),
        "confusions": [
            {"true": t, "predicted": p, "count": n}
            for (t, p), n in confusions.most_common(TOP_CONFUSIONS)
        ],
    }


def evaluate_classifier(
    model: SideViewNet,
    graph: GoalGraph,
    pairs: Pairs,
    manifest: dict[str, Any],
    meta: dict[str, Any],
    device: torch.device,
    noise: bool = False,
    seed: int = 0,
) -> dict[str, Any]:
    """``accuracy_report`` of ``model`` (checkpoint ``meta``) on the pairs of a data set
    (``evaluation_pairs``), clean or with the augmentation noise; ValueError from
    ``check_rendering``."""
    check_rendering(meta, manifest)
    scored, split = evaluation_pairs(pairs, manifest, meta)
    if not len(scored):
        raise ValueError(f"no {split} pairs to score")
    transform = None
    if noise:
        generator = torch.Generator(device=device).manual_seed(seed)

        def transform(x: torch.Tensor) -> torch.Tensor:
            return augment(x, generator)

    images = classifier_views(torch.from_numpy(scored.images).to(device), model.views)
    structures, flags = predict(model.to(device), images, transform)
    return {"split": split, "noise": noise, **accuracy_report(graph, scored, structures, flags)}


def _accuracy_bars(ax: Any, rates: dict[str, dict[str, Any]], color: str) -> None:
    """One bar per entry of ``rates`` (``_rate`` dicts), labelled with accuracy and count."""
    accs = [100 * (r["accuracy"] or 0.0) for r in rates.values()]
    bars = ax.bar(range(len(rates)), accs, color=color, tick_label=list(rates))
    for bar, r, acc in zip(bars, rates.values(), accs, strict=True):
        ax.annotate(
            f"{acc:.1f}%\nn={r['pairs']}",
            (bar.get_x() + bar.get_width() / 2, bar.get_height()),
            ha="center",
            va="bottom",
            fontsize=8,
        )
    ax.set_ylim(0, 115)


def write_report(report: dict[str, Any], json_path: Path, png_path: Path) -> None:
    """The report as JSON and as a PNG: accuracy per height, by margin and by rule, and the
    top confusions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import MaxNLocator

    json_path.parent.mkdir(parents=True, exist_ok=True)
    json_path.write_text(json.dumps(report, indent=2) + "\n")
    fig, (left, middle, rules, right) = plt.subplots(
        1, 4, figsize=(20, 4.6), width_ratios=(1, 1, 1.3, 1.4)
    )
    _accuracy_bars(left, report["per_height"], "tab:blue")
    left.set_xlabel("height of the true structure (layers)")
    left.set_ylabel("accuracy (structure and flag) %")
    left.set_title("per height")
    _accuracy_bars(middle, report["per_margin"], "tab:green")
    middle.tick_params(axis="x", labelsize=8)
    middle.set_xlabel("distance of the reading from a rule's boundary")
    middle.set_title("by margin")
    _accuracy_bars(rules, report["per_rule"], "tab:purple")
    rules.tick_params(axis="x", labelsize=7, labelrotation=60)
    rules.set_title("by the rule of the nearest boundary")
    confusions = report["confusions"][::-1]
    if confusions:
        labels = [f"{c['true']} -> {c['predicted']}" for c in confusions]
        right.barh(labels, [c["count"] for c in confusions], color="tab:red")
        right.set_xlabel("pairs")
        right.xaxis.set_major_locator(MaxNLocator(integer=True))
        right.tick_params(axis="y", labelsize=8)
    else:
        right.text(0.5, 0.5, "no confusions", ha="center", va="center")
        right.set_yticks([])
    right.set_title(f"top {TOP_CONFUSIONS} confusions (true -> predicted; * = flagged)")
    noise = "with Perlin+blur noise" if report["noise"] else "clean images"
    fig.suptitle(
        f"side-view classifier, {report['split']} pairs ({report['pairs']}), {noise}:"
        f" accuracy {100 * report['accuracy']:.2f}%"
    )
    fig.tight_layout()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png_path, dpi=110)
    plt.close(fig)
