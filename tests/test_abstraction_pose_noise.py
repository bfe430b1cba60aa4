"""The exact rules on noisy true poses: what a pose-regressing reader of a given precision
would read, over the same states as the scripted collection."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from typer.testing import CliRunner

from common.goal_graph import default_graph
from services.abstraction.collect import CollectOptions, collect
from services.abstraction.dataset import load_pairs
from services.abstraction.evaluate import accuracy_report
from services.abstraction.pose_noise import PoseError, perturbed, pose_noise, unit_draws
from services.blocks import geometry as g
from services.cli.main import app

GRAPH = default_graph()
OPTIONS = CollectOptions(max_height=3, seed=4, side_supersample=1)


def test_without_error_the_report_is_that_of_the_collection_read_perfectly(tmp_path) -> None:
    collect(tmp_path / "d", GRAPH, 150, OPTIONS)
    pairs, _, _ = load_pairs(tmp_path / "d")
    (report,) = pose_noise(GRAPH, 150, OPTIONS, [PoseError(0.0)])
    perfect = accuracy_report(GRAPH, pairs, pairs.structures.astype(np.int64), pairs.flags)
    assert report == {"sigma_mm": 0.0, "yaw_sigma_rad": 0.0, **perfect}
    assert report["accuracy"] == 1.0 and report["flagged"]["pairs"] > 0


def test_the_accuracy_falls_as_the_pose_error_grows() -> None:
    errors = [PoseError(s) for s in (0.0002, 0.002, 0.02)]
    fine, coarse, wild = (r["accuracy"] for r in pose_noise(GRAPH, 300, OPTIONS, errors))
    assert 1.0 > fine > coarse > wild
    assert wild < 0.7  # 2 cm moves blocks off their pairs, layers and the platform


def test_yaw_error_alone_changes_readings() -> None:
    (report,) = pose_noise(GRAPH, 300, OPTIONS, [PoseError(0.0, yaw_sigma_rad=0.3)])
    assert report["accuracy"] < 1.0 and report["yaw_sigma_rad"] == 0.3


def test_a_sigma_reads_the_same_wherever_it_sits_in_the_list() -> None:
    alone = pose_noise(GRAPH, 200, OPTIONS, [PoseError(0.001)], seed=3)[0]
    listed = pose_noise(GRAPH, 200, OPTIONS, [PoseError(0.0005), PoseError(0.001)], seed=3)[1]
    assert alone == listed and alone["accuracy"] < 1.0
    other = pose_noise(GRAPH, 200, OPTIONS, [PoseError(0.001)], seed=4)[0]
    assert other["accuracy"] != alone["accuracy"] or other["confusions"] != alone["confusions"]


def test_perturbed_poses_move_by_the_drawn_error_and_nothing_else() -> None:
    pose = g.BlockPose("cube", np.array([0.1, 0.0, 0.025]), g.euler_matrix(yaw=0.2))
    same = perturbed([pose], PoseError(0.0), unit_draws(1, np.random.default_rng(0)))[0]
    assert np.array_equal(same.position, pose.position)
    assert np.array_equal(same.rotation, pose.rotation)
    draws = unit_draws(4000, np.random.default_rng(1))
    moved = perturbed([pose] * 4000, PoseError(0.001, 0.01), draws)
    shifts = np.array([m.position - pose.position for m in moved])
    assert np.allclose(shifts.std(axis=0), 0.001, rtol=0.05)
    assert np.allclose(shifts.mean(axis=0), 0.0, atol=1e-4)
    turns = np.array([math.atan2(m.rotation[1, 0], m.rotation[0, 0]) - 0.2 for m in moved])
    assert turns.std() == pytest.approx(0.01, rel=0.05)
    assert all(m.kind == "cube" and np.allclose(m.rotation[2], [0, 0, 1]) for m in moved)


def test_bad_errors_are_refused() -> None:
    for sigma, yaw in ((-0.001, 0.0), (math.nan, 0.0), (0.0, math.inf)):
        with pytest.raises(ValueError, match="finite and >= 0"):
            PoseError(sigma, yaw)
    with pytest.raises(ValueError, match=r"need \(2, 4\) draws"):
        perturbed(
            [g.BlockPose("cube", np.zeros(3), np.eye(3))] * 2, PoseError(0.0), np.zeros((1, 4))
        )
    with pytest.raises(ValueError, match="at least one pose error"):
        pose_noise(GRAPH, 10, OPTIONS, [])


def test_the_command_prints_one_summary_per_error_and_writes_the_reports(tmp_path) -> None:
    args = ["abstraction", "pose-noise", "--pairs", "60", "--max-height", "2", "--seed", "3"]
    result = CliRunner().invoke(app, [*args, "--sigma-mm", "0,1", "--out", str(tmp_path / "r")])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert [e["sigma_mm"] for e in summary["errors"]] == [0.0, 1.0]
    assert summary["errors"][0]["accuracy"] == 1.0 and summary["states"] == 60
    reports = json.loads((tmp_path / "r").read_text())
    assert [r["pairs"] for r in reports] == [60, 60] and "per_rule" in reports[1]
    bad = CliRunner().invoke(app, [*args, "--sigma-mm", "0,x"])
    assert bad.exit_code == 2 and "comma-separated numbers, got '0,x'" in bad.output
    for sigmas in ("-1", "inf", "nan"):
        bad = CliRunner().invoke(app, [*args, "--sigma-mm", sigmas])
        assert bad.exit_code == 2 and "finite and >= 0" in bad.output, sigmas
    made = CliRunner().invoke(app, [*args, "--out", str(tmp_path / "new" / "r")])
    assert made.exit_code == 0 and (tmp_path / "new" / "r").exists()  # --out makes its folder
