"""Tall scenes: a share of a collection's scenes builds its low layers without wrong places
and unrecorded, and records from a set height on, so the rare tall states are common."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from common.goal_graph import default_graph
from services.abstraction.collect import CollectOptions, collect
from services.abstraction.dataset import DataError, load_pairs
from services.abstraction.evaluate import evaluation_pairs
from services.abstraction.train import (
    TrainOptions,
    checkpoint_meta,
    fingerprint,
    same_collection,
    trained_on,
)
from services.cli.main import app

GRAPH = default_graph()
BASE = CollectOptions(max_height=3, seed=3, side_supersample=1)
TALL = replace(BASE, tall_share=1.0, tall_from_height=2)


def _scene_starts(scenes: np.ndarray) -> np.ndarray:
    return np.flatnonzero(np.r_[True, scenes[1:] != scenes[:-1]])


def test_a_tall_scene_is_recorded_from_its_first_state_of_the_set_height(tmp_path: Path) -> None:
    collect(tmp_path / "d", GRAPH, 120, replace(TALL, wrong_place_prob=1.0))
    pairs, manifest, _ = load_pairs(tmp_path / "d")
    assert manifest["tall_share"] == 1.0 and manifest["tall_from_height"] == 2
    starts = _scene_starts(pairs.scenes)
    heights = GRAPH.height_table[pairs.structures]
    assert len(starts) >= 10
    # Every place below layer 2 is exact although every later one is wrong: each scene's
    # first recorded state is its unflagged second layer, and nothing lower comes before.
    assert (heights[starts] == 2).all() and not pairs.flags[starts].any()
    # Most scenes get there (3/4 here); with every place wrong none of a plain collection's
    # scenes stands unflagged at height 2.
    assert len(starts) >= 0.6 * (pairs.scenes[-1] + 1)


def test_a_share_of_tall_scenes_raises_the_tall_states_share(tmp_path: Path) -> None:
    collect(tmp_path / "base", GRAPH, 300, BASE)
    collect(tmp_path / "mixed", GRAPH, 300, replace(TALL, tall_share=0.5))
    base, _, _ = load_pairs(tmp_path / "base")
    mixed, _, _ = load_pairs(tmp_path / "mixed")
    tall = [(GRAPH.height_table[p.structures] == 3).mean() for p in (base, mixed)]
    assert tall[1] > 2 * tall[0]
    firsts = GRAPH.height_table[mixed.structures[_scene_starts(mixed.scenes)]]
    assert set(np.unique(firsts)) == {0, 2}  # a reset, or a tall scene's second layer


GOLDEN_STRUCTURES = (
    "0 0 4 4 14 14 35 0 0 4 4 11 11 13 13 12 0 0 5 0 0 2 2 3 3 6 6 8 0 0 2 2 0 0 0 2 2 2 2 3"
    " 0 0 2 2 3 3 3 0 0 2 2 3 3 7 7 8 8 20 0 0 0 0 0 4 4 11 11 13 13 30 0 0 5 0 0 4 4 0 0 0"
)
GOLDEN_SCENE_LENGTHS = "7 9 3 9 5 7 7 11 3 9 3 5 2"
GOLDEN_FLAGGED = "15 32 60 77"


def test_no_tall_share_is_the_collection_from_before_the_option(tmp_path: Path) -> None:
    # BASE's first 80 pairs as collected at 773e673, before tall scenes.
    collect(tmp_path / "d", GRAPH, 80, BASE)
    pairs, manifest, _ = load_pairs(tmp_path / "d")
    assert " ".join(map(str, pairs.structures)) == GOLDEN_STRUCTURES
    assert " ".join(map(str, np.bincount(pairs.scenes))) == GOLDEN_SCENE_LENGTHS
    assert " ".join(map(str, np.flatnonzero(pairs.flags))) == GOLDEN_FLAGGED
    assert manifest["scene_end"] == manifest["scenes"] == 13
    with pytest.raises(ValueError, match="a tall-from height is for a tall share above 0"):
        replace(BASE, tall_from_height=2)


def test_a_tall_collection_is_told_apart_from_one_without_tall_scenes() -> None:
    base = {"graph": "paper", "seed": 5, "pairs": 10, "scenes": 3, "max_height": 5}
    base |= {"source": "scripted", "wrong_place_prob": 0.2}
    new_base = {**base, "tall_share": 0.0, "tall_from_height": 3}
    tall = {**base, "tall_share": 0.5, "tall_from_height": 4}
    assert not trained_on(fingerprint(tall), base)  # a manifest from before the option
    assert not same_collection(fingerprint(base), tall)  # a checkpoint from before it
    assert not same_collection(fingerprint(tall), {**tall, "tall_from_height": 3})
    assert trained_on(fingerprint(base), new_base) and trained_on(fingerprint(new_base), base)
    # A record with ids that did not skip matches the same data from before scene_end.
    assert trained_on(fingerprint({**new_base, "scene_end": 3}), base)
    assert not trained_on(fingerprint({**new_base, "scene_end": 4}), base)
    assert same_collection(fingerprint(tall), {**tall, "pairs": 99, "scenes": 30})


def test_a_longer_run_of_a_tall_collection_is_scored_beyond_the_last_scene_id(tmp_path) -> None:
    options = replace(TALL, tall_share=0.5)
    short = collect(tmp_path / "short", GRAPH, 60, options)
    assert short["scene_end"] > short["scenes"]  # tall scenes that recorded nothing
    meta = checkpoint_meta(short, TrainOptions(held_out=0.3), [])
    collect(tmp_path / "long", GRAPH, 200, options)
    pairs, manifest, _ = load_pairs(tmp_path / "long")
    unseen, split = evaluation_pairs(pairs, manifest, meta)
    assert split == "unseen scenes"
    trained_ids = set(load_pairs(tmp_path / "short")[0].scenes.tolist())
    assert unseen.scenes.min() == short["scene_end"] and not trained_ids & set(unseen.scenes)
    path = tmp_path / "short" / "manifest.json"
    path.write_text(json.dumps({**short, "scene_end": short["scene_end"] + 1}))
    with pytest.raises(DataError, match="is not one past the last scene id"):
        load_pairs(tmp_path / "short")
    older = {k: v for k, v in short.items() if k != "scene_end"}  # as if from before it
    path.write_text(json.dumps(older))
    with pytest.raises(DataError, match=f"scene id {short['scene_end'] - 1} with"):
        load_pairs(tmp_path / "short")


def test_a_tall_share_with_no_goal_that_tall_is_refused_before_any_work(tmp_path) -> None:
    options = CollectOptions(max_height=6, tall_share=0.5, tall_from_height=5)
    with pytest.raises(ValueError, match="no goal of Λ6 is taller than 5"):
        collect(tmp_path / "d", GRAPH, 10, options)
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize(
    ("more", "message"),
    [
        (["--tall-from-height", "2"], "--tall-from-height needs a --tall-share above 0"),
        (["--tall-share", "0.5", "--tall-from-height", "2"], "below the max height 2, got 2"),
        (["--tall-share", "0.5", "--agent", "c.pt"], "--tall-share, --tall-from-height"),
    ],
)
def test_bad_tall_settings_are_refused_before_any_work(
    tmp_path: Path, more: list[str], message: str
) -> None:
    out = tmp_path / "d"
    args = ["abstraction", "collect", "--out", str(out), "--pairs", "10", "--max-height", "2"]
    result = CliRunner().invoke(app, [*args, *more])
    assert result.exit_code == 2 and message in result.output
    assert not out.exists()


def test_collect_tall_scenes_from_the_command_line(tmp_path: Path) -> None:
    args = ["abstraction", "collect", "--out", str(tmp_path / "d"), "--pairs", "30"]
    args += ["--max-height", "2", "--seed", "2", "--side-supersample", "1"]
    result = CliRunner().invoke(app, [*args, "--tall-share", "1", "--tall-from-height", "1"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output.strip().splitlines()[-1])
    assert summary["tall_share"] == 1.0 and summary["tall_from_height"] == 1
    pairs, _, _ = load_pairs(tmp_path / "d")
    assert (GRAPH.height_table[pairs.structures[_scene_starts(pairs.scenes)]] == 1).all()
