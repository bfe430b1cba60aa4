"""Classifier benchmark: training and prediction throughput of the side-view classifier.

Each precision trains through ``train_classifier`` itself (one epoch, nothing held out)
on synthetic pairs: random 8-bit side views with random labels, so the figure is the cost
of the training step a real run takes (batch assembly, augmentation, forward, backward,
Adam), not of its data. Precisions are interleaved over ``repeats`` rounds so machine load
hits them alike, and each figure is the median round. Prediction (``predict``, float32, as
``eval`` and the acting abstraction run it) is timed on the same images, with the last
network trained.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np
import torch

from common.goal_graph import GoalGraph
from common.precision import PRECISIONS, checked_precisions
from services.abstraction.classifier import predict
from services.abstraction.dataset import Pairs, image_shape
from services.abstraction.train import TrainOptions, train_classifier


def synthetic_pairs(count: int, graph: GoalGraph, seed: int = 0, views: int = 1) -> Pairs:
    """``count`` pairs of random uint8 images of ``views`` views and random (structure,
    flag) labels, one scene each."""
    rng = np.random.default_rng(seed)
    return Pairs(
        rng.integers(0, 256, (count, *image_shape(views)), dtype=np.uint8),
        rng.integers(0, len(graph), count).astype(np.int16),
        rng.random(count) < 0.1,
        np.arange(count, dtype=np.int32),
        np.full(count, np.inf, dtype=np.float32),
        np.full(count, -1, dtype=np.int8),
    )


def run_classifier_bench(
    graph: GoalGraph,
    options: TrainOptions,
    batches: int,
    repeats: int,
    device: torch.device,
    precisions: Sequence[str] = PRECISIONS,
    views: int = 1,
) -> dict[str, Any]:
    """Training examples/s per precision and prediction examples/s of a classifier with
    ``options``' architecture reading ``views`` views, over ``batches`` batches a round;
    ValueError for an unknown precision or a count below 1."""
    precisions = checked_precisions(precisions)
    if batches < 1 or repeats < 1:
        raise ValueError(f"batches and repeats must be >= 1, got {batches}, {repeats}")
    pairs = synthetic_pairs(batches * options.batch_size, graph, views=views)
    rounds: dict[str, list[float]] = {p: [] for p in precisions}
    for _ in range(repeats):
        for precision in precisions:
            run = replace(options, epochs=1, held_out=0.0, precision=precision)
            model, history = train_classifier(pairs, graph, run, device)
            rounds[precision].append(len(pairs) / history[0].seconds)
    images = torch.from_numpy(pairs.images).to(device)
    predict(model, images[: options.batch_size])  # warm-up
    start = time.perf_counter()
    predict(model, images)
    predict_rate = len(pairs) / (time.perf_counter() - start)
    train = {p: round(statistics.median(r), 1) for p, r in rounds.items()}
    result: dict[str, Any] = {
        "device": str(device),
        "threads": torch.get_num_threads(),
        "batch_size": options.batch_size,
        "width": options.width,
        "augment": options.augment,
        "views": views,
        "late_fusion": options.late_fusion,
        "examples_per_round": len(pairs),
        "repeats": repeats,
        "train_examples_per_s": train,
        "train_rounds_examples_per_s": {p: [round(x, 1) for x in r] for p, r in rounds.items()},
        "predict_examples_per_s": round(predict_rate, 1),
    }
    if "fp32" in train and "bf16" in train:
        result["bf16_speedup"] = round(train["bf16"] / train["fp32"], 2)
    return result
