"""`gspl abstraction compare`: classifiers scored on the pairs none of them trained on,
with binomial and paired standard errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.goal_graph import default_graph
from services.abstraction.classifier import SideViewNet, predict, save_classifier
from services.abstraction.collect import CollectOptions, collect
from services.abstraction.compare import (
    Entrant,
    common_mask,
    paired_difference,
    standard_error,
)
from services.abstraction.dataset import load_pairs
from services.abstraction.train import (
    TrainOptions,
    checkpoint_meta,
    held_out_mask,
    train_classifier,
)
from services.cli.main import app

GRAPH = default_graph()
CPU = torch.device("cpu")
OPTIONS = CollectOptions(max_height=2, seed=4, side_supersample=1)


def _entrant(name: str, manifest: dict, **options: object) -> Entrant:
    torch.manual_seed(len(name))
    model = SideViewNet(len(GRAPH), width=4)
    return Entrant(name, model, checkpoint_meta(manifest, TrainOptions(**options), []))


def test_the_paired_difference_counts_the_pairs_only_one_gets_right() -> None:
    reference = np.array([True, True, False, False, True])
    other = np.array([True, False, True, True, True])
    d = paired_difference(reference, other)
    assert (d["only_reference_right"], d["only_this_right"]) == (1, 2)
    assert d["difference"] == pytest.approx(0.2)
    assert d["standard_error"] == pytest.approx(math.sqrt((3 / 5 - 0.04) / 5), abs=1e-5)
    assert paired_difference(reference, reference)["standard_error"] == 0.0
    assert standard_error(np.array([True, True, True, False])) == pytest.approx(0.21651, abs=1e-5)
    assert standard_error(np.array([], dtype=bool)) is None
    none = np.array([], dtype=bool)
    assert paired_difference(none, none) == {
        "pairs": 0,
        "difference": None,
        "standard_error": None,
        "only_reference_right": 0,
        "only_this_right": 0,
    }


def test_the_common_pairs_are_those_no_classifier_trained_on(tmp_path: Path) -> None:
    short = collect(tmp_path / "short", GRAPH, 60, OPTIONS)
    collect(tmp_path / "long", GRAPH, 150, OPTIONS)
    pairs, long, _ = load_pairs(tmp_path / "long")
    entrants = [_entrant("short", short, held_out=0.3), _entrant("long", long, held_out=0.3)]
    mask, splits = common_mask(pairs, long, entrants)
    assert splits == {"short": "unseen scenes", "long": "held-out"}
    expected = held_out_mask(pairs.scenes, 0.3, 0) & (pairs.scenes >= short["scenes"])
    assert expected.any() and np.array_equal(mask, expected)

    with pytest.raises(ValueError, match="two or more distinct classifiers"):
        common_mask(pairs, long, entrants[:1])
    with pytest.raises(ValueError, match="two or more distinct classifiers"):
        common_mask(pairs, long, [entrants[0], entrants[0]])
    seeds = [s for s in range(1, 20) if not (held_out_mask(pairs.scenes, 0.1, s) & mask).any()]
    apart = _entrant("apart", long, held_out=0.1, seed=seeds[0])  # held out elsewhere
    with pytest.raises(ValueError, match="no pair of this data lies outside every classifier"):
        common_mask(pairs, long, [*entrants, apart])


def test_cli_compare_scores_each_classifier_on_the_common_pairs(tmp_path: Path) -> None:
    short = collect(tmp_path / "short", GRAPH, 60, OPTIONS)
    collect(tmp_path / "long", GRAPH, 150, OPTIONS)
    pairs, long, _ = load_pairs(tmp_path / "long")
    options = TrainOptions(epochs=4, batch_size=8, width=4, held_out=0.3, augment=False)
    trained, _ = train_classifier(load_pairs(tmp_path / "short")[0], GRAPH, options, CPU)
    entrants = [
        Entrant("a", trained, checkpoint_meta(short, options, [])),
        _entrant("bb", long, held_out=0.3),  # untrained
    ]
    paths = []
    for e in entrants:
        paths.append(tmp_path / f"{e.name}.pt")
        save_classifier(paths[-1], e.model, e.meta)
    args = ["abstraction", "compare", "--data", str(tmp_path / "long"), "--device", "cpu"]
    args += [f"--ckpt={p}" for p in paths]
    result = CliRunner().invoke(app, [*args, "--json", "--out", str(tmp_path / "c.json")])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert json.loads((tmp_path / "c.json").read_text()) == report
    mask, _ = common_mask(pairs, long, entrants)
    scored = pairs.take(mask)
    assert report["pairs"] == int(mask.sum()) and report["reference"] == str(paths[0])
    rights = []
    for e, path in zip(entrants, paths, strict=True):
        structures, flags = predict(e.model, torch.from_numpy(scored.images))
        rights.append((structures == scored.structures) & (flags == scored.flags))
        assert report["classifiers"][str(path)]["accuracy"] == round(float(rights[-1].mean()), 4)
    paired = report["paired_with_reference"][str(paths[1])]["all"]
    assert paired == paired_difference(*rights) and paired["only_reference_right"] > 0
    one = CliRunner().invoke(app, [*args[:-2], f"--ckpt={paths[0]}"])
    assert one.exit_code != 0 and "two or more distinct classifiers" in one.output
    same = [f"--ckpt={paths[0]}", f"--ckpt={tmp_path}/./{paths[0].name}"]
    twice = CliRunner().invoke(app, [*args[:-2], *same])
    assert twice.exit_code != 0 and "two or more distinct classifiers" in twice.output
