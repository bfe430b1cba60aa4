"""`gspl bench classifier`: one JSON object with the training rate of each precision,
measured through the training loop itself, and the prediction rate."""

from __future__ import annotations

import json

import numpy as np
import torch
from typer.testing import CliRunner

from common.goal_graph import default_graph
from services.bench.classifier import synthetic_pairs
from services.cli.main import app


def test_synthetic_pairs_are_valid_labels_of_the_graph() -> None:
    graph = default_graph()
    pairs = synthetic_pairs(50, graph, seed=3)
    assert pairs.images.shape == (50, 72, 72) and pairs.images.dtype == np.uint8
    assert pairs.structures.min() >= 0 and pairs.structures.max() < len(graph)
    assert len(np.unique(pairs.scenes)) == 50
    assert np.array_equal(synthetic_pairs(50, graph, seed=3).images, pairs.images)


def test_bench_classifier_prints_rates_per_precision() -> None:
    torch.set_num_threads(1)
    args = ["bench", "classifier", "--batches", "2", "--repeats", "2", "--width", "4"]
    result = CliRunner().invoke(app, [*args, "--batch-size", "8", "--threads", "1"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert set(report["train_examples_per_s"]) == {"fp32", "bf16"}
    assert all(len(r) == 2 for r in report["train_rounds_examples_per_s"].values())
    assert all(rate > 0 for rate in report["train_examples_per_s"].values())
    assert report["predict_examples_per_s"] > 0 and report["examples_per_round"] == 16
    ratio = report["train_examples_per_s"]["bf16"] / report["train_examples_per_s"]["fp32"]
    assert report["bf16_speedup"] == round(ratio, 2)


def test_bench_classifier_refuses_an_unknown_precision() -> None:
    result = CliRunner().invoke(app, ["bench", "classifier", "--precision", "fp16"])
    assert result.exit_code == 2 and "precisions must be among" in result.output


def test_bench_classifier_times_a_late_fusion_net_on_two_views() -> None:
    torch.set_num_threads(1)
    args = ["bench", "classifier", "--batches", "1", "--repeats", "1", "--width", "4"]
    extra = ["--batch-size", "8", "--precision", "fp32", "--views", "2", "--late-fusion"]
    result = CliRunner().invoke(app, [*args, *extra])
    assert result.exit_code == 0, result.output
    report = json.loads(result.stdout.strip().splitlines()[-1])
    assert (report["views"], report["late_fusion"]) == (2, True)
    assert report["train_examples_per_s"]["fp32"] > 0
    assert synthetic_pairs(4, default_graph(), views=2).images.shape == (4, 2, 72, 72)
