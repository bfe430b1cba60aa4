"""Which pairs `eval` scores: a longer run of a classifier's collection is scored on the
scenes beyond its training data's only, since that run repeats the training scenes first."""

from __future__ import annotations

import json
from dataclasses import fields, replace
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from common.goal_graph import default_graph
from services.abstraction.agent_collect import AgentCollectOptions
from services.abstraction.collect import CollectOptions, collect
from services.abstraction.dataset import MANIFEST, Pairs, load_pairs
from services.abstraction.evaluate import evaluation_pairs
from services.abstraction.train import (
    FINGERPRINT_KEYS,
    SETTING_KEYS,
    SOURCE_KEYS,
    TrainOptions,
    checkpoint_meta,
)
from services.cli.main import app

GRAPH = default_graph()
OPTIONS = CollectOptions(max_height=2, seed=4, side_supersample=1)


def test_a_longer_run_of_a_collection_repeats_the_shorter_one_first(tmp_path: Path) -> None:
    short = collect(tmp_path / "short", GRAPH, 60, OPTIONS, chunk=25)
    collect(tmp_path / "long", GRAPH, 150, OPTIONS, chunk=40)
    first, _, _ = load_pairs(tmp_path / "short")
    longer, manifest, _ = load_pairs(tmp_path / "long")
    head = longer.take(np.arange(60))
    for field in (f.name for f in fields(Pairs)):
        assert np.array_equal(getattr(head, field), getattr(first, field)), field
    assert manifest["scenes"] > short["scenes"]


def test_eval_scores_only_the_scenes_beyond_the_training_data(tmp_path: Path) -> None:
    trained = collect(tmp_path / "short", GRAPH, 60, OPTIONS)
    meta = checkpoint_meta(trained, TrainOptions(held_out=0.3), [])
    pairs, manifest, _ = load_pairs(tmp_path / "short")
    held, split = evaluation_pairs(pairs, manifest, meta)
    assert split == "held-out" and 0 < len(held) < len(pairs)

    collect(tmp_path / "long", GRAPH, 150, OPTIONS)
    pairs, manifest, _ = load_pairs(tmp_path / "long")
    unseen, split = evaluation_pairs(pairs, manifest, meta)
    beyond = pairs.scenes >= trained["scenes"]
    assert split == "unseen scenes" and len(unseen) == int(beyond.sum()) > 0
    assert np.array_equal(unseen.scenes, pairs.scenes[beyond])

    collect(tmp_path / "other", GRAPH, 40, CollectOptions(max_height=2, seed=5))
    pairs, manifest, _ = load_pairs(tmp_path / "other")
    scored, split = evaluation_pairs(pairs, manifest, meta)
    assert split == "all" and scored is pairs  # no copy of the images
    collect(tmp_path / "lower", GRAPH, 40, CollectOptions(max_height=1, seed=4))
    pairs, manifest, _ = load_pairs(tmp_path / "lower")
    assert evaluation_pairs(pairs, manifest, meta)[1] == "all"

    collect(tmp_path / "shorter", GRAPH, 30, OPTIONS)
    pairs, manifest, _ = load_pairs(tmp_path / "shorter")
    with pytest.raises(ValueError, match="no scene of this data lies beyond the"):
        evaluation_pairs(pairs, manifest, meta)
    assert meta["data"]["scene_end"] == trained["scenes"]  # no id skipped
    for key in ("scene_end", "scenes"):
        data = {k: v for k, v in meta["data"].items() if k != "scene_end" or key == k}
        forged = {**meta, "data": {**data, key: "many"}}
        with pytest.raises(ValueError, match="data record has scene end 'many', not a count"):
            evaluation_pairs(pairs, manifest, forged)


RECORDING_KEYS = {"side_supersample", "cross_view"}
"""Collection settings of how frames are recorded, which keep the scenes."""


def test_every_collection_setting_is_in_the_data_fingerprint_or_keeps_the_scenes() -> None:
    named = {*FINGERPRINT_KEYS, *SOURCE_KEYS, *SETTING_KEYS}
    assert not named & RECORDING_KEYS
    for options in (CollectOptions, AgentCollectOptions):
        assert {f.name for f in fields(options)} <= named | RECORDING_KEYS, options.__name__


def test_a_run_that_records_frames_otherwise_is_a_run_of_the_collection(tmp_path: Path) -> None:
    trained = collect(tmp_path / "short", GRAPH, 60, OPTIONS)
    meta = checkpoint_meta(trained, TrainOptions(held_out=0.3), [])
    collect(tmp_path / "cross", GRAPH, 150, replace(OPTIONS, cross_view=True))
    pairs, manifest, _ = load_pairs(tmp_path / "cross")
    unseen, split = evaluation_pairs(pairs, manifest, meta)
    assert split == "unseen scenes" and (unseen.scenes >= trained["scenes"]).all()
    assert len(unseen) < len(pairs)  # the training scenes left out
    older = {k: v for k, v in manifest.items() if k != "yaw_noise_rad"}  # predates the setting
    assert evaluation_pairs(pairs, older, meta)[1] == "unseen scenes"
    # a folder of the retired distinct_frames (repeats skipped) reads as any other
    distinct = {**manifest, "distinct_frames": True, "repeats_skipped": 9}
    (tmp_path / "cross" / MANIFEST).write_text(json.dumps(distinct))
    pairs, manifest, _ = load_pairs(tmp_path / "cross")
    assert manifest["distinct_frames"] is True and len(pairs) == 150
    assert evaluation_pairs(pairs, manifest, meta)[1] == "unseen scenes"


def test_a_collection_with_other_settings_is_not_a_run_of_it(tmp_path: Path) -> None:
    trained = collect(tmp_path / "short", GRAPH, 60, OPTIONS)
    meta = checkpoint_meta(trained, TrainOptions(held_out=0.3), [])
    assert meta["data"]["yaw_noise_rad"] == OPTIONS.yaw_noise_rad
    before = {k: v for k, v in meta["data"].items() if k not in SETTING_KEYS}
    old = {**meta, "data": before}  # a checkpoint from before settings were fingerprinted
    changes = {"yaw": {"yaw_noise_rad": 0.1}, "wrong": {"wrong_place_prob": 0.5}}
    for name, change in changes.items():
        collect(tmp_path / name, GRAPH, 150, replace(OPTIONS, **change))
        pairs, manifest, _ = load_pairs(tmp_path / name)
        assert evaluation_pairs(pairs, manifest, meta)[1] == "all", name
        assert evaluation_pairs(pairs, manifest, old)[1] == "unseen scenes", name
    collect(tmp_path / "long", GRAPH, 150, OPTIONS)
    pairs, manifest, _ = load_pairs(tmp_path / "long")
    assert evaluation_pairs(pairs, manifest, meta)[1] == "unseen scenes"
    pairs, manifest, _ = load_pairs(tmp_path / "short")
    assert evaluation_pairs(pairs, manifest, old)[1] == "held-out"


@pytest.mark.parametrize(
    ("options", "message"),
    [
        (None, "held_out None, not in"),
        ({"seed": 0}, "held_out None, not in"),
        ({"held_out": 1.5, "seed": 0}, "held_out 1.5, not in"),
        ({"held_out": 0.1, "seed": "0"}, "seed '0', not an int"),
        ({"held_out": 0.1, "seed": -1}, "seed -1, not an int"),
    ],
)
def test_a_malformed_split_record_is_refused(tmp_path: Path, options: object, message: str):
    trained = collect(tmp_path / "d", GRAPH, 20, OPTIONS)
    meta = {**checkpoint_meta(trained, TrainOptions(), []), "options": options}
    pairs, manifest, _ = load_pairs(tmp_path / "d")
    with pytest.raises(ValueError, match=f"the classifier's options record {message}"):
        evaluation_pairs(pairs, manifest, meta)


def test_cli_eval_on_a_longer_run_reports_unseen_scenes(tmp_path: Path) -> None:
    runner = CliRunner()
    short, long, ckpt = tmp_path / "short", tmp_path / "long", tmp_path / "c.pt"
    for folder, pairs in ((short, "60"), (long, "150")):
        args = ["abstraction", "collect", "--out", str(folder), "--pairs", pairs]
        result = runner.invoke(app, [*args, "--max-height", "2", "--seed", "4"])
        assert result.exit_code == 0, result.output
    args = ["abstraction", "train", "--data", str(short), "--out", str(ckpt), "--epochs", "1"]
    result = runner.invoke(app, [*args, "--width", "4", "--held-out", "0.3", "--device", "cpu"])
    assert result.exit_code == 0, result.output
    args = ["abstraction", "eval", "--data", str(long), "--ckpt", str(ckpt), "--device", "cpu"]
    result = runner.invoke(app, [*args, "--json"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output.strip().splitlines()[-1])
    pairs, _, _ = load_pairs(long)
    seen = json.loads((short / "manifest.json").read_text())["scenes"]
    assert report["split"] == "unseen scenes"
    assert report["pairs"] == int((pairs.scenes >= seen).sum())
    args = ["abstraction", "eval", "--data", str(short), "--ckpt", str(ckpt), "--device", "cpu"]
    assert runner.invoke(app, args).output.startswith("held-out pairs ")
