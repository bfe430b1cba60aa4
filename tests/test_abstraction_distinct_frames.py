"""Collecting distinct frames: a frame that repeats its scene's previous one is skipped, the
rest are the frames an all-frames collection of the same seed stores, in order."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
from typer.testing import CliRunner

from common.goal_graph import AbstractState, default_graph
from services.abstraction.collect import CollectOptions, collect
from services.abstraction.dataset import ChunkWriter, load_pairs
from services.cli.main import app

GRAPH = default_graph()


def test_the_writer_skips_only_a_repeat_of_the_same_scenes_previous_frame(tmp_path) -> None:
    writer = ChunkWriter(tmp_path / "d", GRAPH, 100, {"distinct_frames": True})
    empty, cube = np.full((72, 72), 0.12), np.full((72, 72), 0.12)
    cube[40:50, 30:40] = 0.05
    root, c = AbstractState(GRAPH.root, False), AbstractState(GRAPH.index("c__"), False)
    added = [
        writer.add(empty, root, 0, np.inf),  # reset
        writer.add(empty, root, 0, np.inf),  # a pick: skipped
        writer.add(empty, root, 1, np.inf),  # the same image in another scene
        writer.add(cube, c, 0, 0.01),
        writer.add(cube + 1e-5, c, 0, 0.01),  # below half a level: the same stored image
        writer.add(cube, AbstractState(c.structure, True), 0, 0.01),  # another state
        writer.add(empty, root, 0, np.inf),  # back to an earlier frame, not the previous
    ]
    assert added == [True, False, True, True, False, True, True]
    writer.flush()
    assert writer.manifest["pairs"] == 5 and writer.manifest["repeats_skipped"] == 2
    every = ChunkWriter(tmp_path / "e", GRAPH, 100, {})
    assert every.add(empty, root, 0, np.inf) and every.add(empty, root, 0, np.inf)
    assert "repeats_skipped" not in every.manifest


def _first_of_runs(pairs) -> np.ndarray:
    """Rows that do not repeat the previous row of their scene (image and state)."""
    keep = np.ones(len(pairs), bool)
    for i in range(1, len(pairs)):
        keep[i] = not (
            pairs.scenes[i] == pairs.scenes[i - 1]
            and np.array_equal(pairs.images[i], pairs.images[i - 1])
            and pairs.structures[i] == pairs.structures[i - 1]
            and pairs.flags[i] == pairs.flags[i - 1]
        )
    return keep


def test_distinct_frames_are_the_all_frames_collection_without_its_repeats(tmp_path) -> None:
    options = CollectOptions(max_height=2, seed=9, side_supersample=1)
    collect(tmp_path / "all", GRAPH, 240, options)
    every, _, _ = load_pairs(tmp_path / "all")
    keep = _first_of_runs(every)
    assert 0.3 < 1 - keep.mean() < 0.6  # picks: about every other frame repeats
    wanted = 100
    manifest = collect(
        tmp_path / "new",
        GRAPH,
        wanted,
        replace(options, distinct_frames=True),
    )
    distinct, _, _ = load_pairs(tmp_path / "new")
    expected = every.take(np.flatnonzero(keep)[:wanted])
    for name in ("images", "structures", "flags", "scenes", "margins", "rules"):
        assert np.array_equal(getattr(distinct, name), getattr(expected, name)), name
    last = np.flatnonzero(keep)[wanted - 1]
    assert manifest["repeats_skipped"] == int((~keep[: last + 1]).sum())
    assert _first_of_runs(distinct).all()


def test_collect_distinct_frames_from_the_command_line(tmp_path: Path) -> None:
    args = ["abstraction", "collect", "--out", str(tmp_path / "d"), "--pairs", "30"]
    args += ["--max-height", "1", "--seed", "2", "--side-supersample", "1", "--distinct-frames"]
    result = CliRunner().invoke(app, args)
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output.strip().splitlines()[-1])
    assert summary["pairs"] == 30 and summary["distinct_frames"] is True
    assert summary["repeats_skipped"] > 0
    pairs, manifest, _ = load_pairs(tmp_path / "d")
    assert _first_of_runs(pairs).all() and manifest["repeats_skipped"] == summary["repeats_skipped"]
