"""Training the side-view classifier: cross-entropy, Adam, Perlin-and-blur augmentation.

The held-out split is by scene: a seeded ``held_out`` fraction of the scene ids is kept
out of training with all its frames, so no frame of a held-out build (nor a near copy of
one, as consecutive frames of a scene often are) is trained on. With ``train_fraction``
below 1 only a seeded fraction of the other scenes is trained on, with the same held-out
scenes, so runs on growing shares of one data set are scored alike (a data-size curve).
With ``augment`` a random ``augment_prob`` fraction of each training batch (all of it at 1,
the default) gets ``common.augment`` (Perlin noise of peak 0.05 on the 0..1 input, then a
Gaussian blur with sigma uniform in 0.5..1); below 1 the network also sees clean images,
as it does at test time. Data with the cross view train a net that reads both views, as
input channels of its first conv or, with ``late_fusion`` (what `gspl abstraction train`
picks for them unless told ``--early-fusion``), each through the convolutions alone. Held-out
accuracy is measured on clean images after every epoch. With the ``cosine`` schedule the
learning rate falls from ``lr`` to 0 over the run's batches (half a cosine, stepped per
batch); ``constant`` keeps it. With ``precision = "bf16"`` the training forward pass (and
so the backward) runs under bfloat16 autocast, as the learner's does; the weights, Adam's
state and the loss stay float32, and held-out accuracy (like every later use of the
checkpoint) is measured in float32. An 8-bit input level survives the cast: bfloat16
keeps 8 significant bits, so the 256 levels map to distinct values.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import torch

from common.augment import augment as augment_images
from common.goal_graph import GoalGraph
from common.precision import Precision, checked_precision, forward_precision
from services.abstraction.classifier import (
    SideViewNet,
    loss_fn,
    predict,
    to_input,
)
from services.abstraction.dataset import (
    SCENE_END_KEY,
    Pairs,
    has_cross_view,
    scene_end,
    side_supersample,
)

LrSchedule = Literal["cosine", "constant"]
LR_SCHEDULES: tuple[LrSchedule, ...] = ("cosine", "constant")

FINGERPRINT_KEYS = ("graph", "seed", "pairs", "scenes", "max_height")
"""Manifest fields that identify a data set (to find the held-out split again)."""
SOURCE_KEYS = ("source", "checkpoint", "policy")
"""... and where its scenes came from, in manifests that record it (since agent collection)."""
SETTING_KEYS = (
    "wrong_place_prob",
    "wrong_place_px",
    "place_jitter_px",
    "footprint_shift_m",
    "yaw_noise_rad",
    "max_steps",
    "num_envs",
    "tall_share",
    "tall_from_height",
)
"""... and the settings that shape its scenes, those the manifest records. How a scene's
frames are recorded (rays per pixel, the cross view) is not among them: it keeps the
scenes, and ``evaluate.check_rendering`` refuses a rendering mismatch.
A checkpoint written before settings were fingerprinted matches on the fields it has, and
a manifest that predates a setting is not told apart on it (both err towards "the same
collection", whose split scores a subset of what another data set's would)."""
SETTING_BEFORE = {"tall_share": 0.0}
"""Settings whose value in a record that predates them is known: no collection had tall
scenes before ``tall_share``, so such a record is told apart from a tall collection."""
LENGTH_KEYS = ("pairs", "scenes", SCENE_END_KEY)
"""The fingerprint fields that say how long a collection ran; the others name it."""


@dataclass(frozen=True)
class TrainOptions:
    """Settings of a training run (recorded in the checkpoint)."""

    epochs: int = 5
    batch_size: int = 64
    lr: float = 1e-3
    augment: bool = True
    augment_prob: float = 1.0  # fraction of each batch augmented
    held_out: float = 0.1  # fraction of scenes
    seed: int = 0
    width: int = 16
    lr_schedule: LrSchedule = "cosine"
    train_fraction: float = 1.0  # of the scenes outside the held-out ones
    late_fusion: bool = False  # cross-view data: each view through the convolutions alone
    precision: Precision = "fp32"  # of the training forward pass: fp32, or bf16 autocast

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1 or self.width < 1 or not self.lr > 0:
            raise ValueError("epochs, batch_size and width must be >= 1 and lr > 0")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(
                f"lr_schedule must be one of {', '.join(LR_SCHEDULES)}, got {self.lr_schedule!r}"
            )
        checked_precision(self.precision)
        if not 0.0 <= self.held_out < 1.0:
            raise ValueError(f"held_out must be in [0, 1), got {self.held_out}")
        if not 0.0 < self.augment_prob <= 1.0:
            raise ValueError(f"augment_prob must be in (0, 1], got {self.augment_prob}")
        if not 0.0 < self.train_fraction <= 1.0:
            raise ValueError(f"train_fraction must be in (0, 1], got {self.train_fraction}")


@dataclass(frozen=True)
class EpochRecord:
    """Figures of one epoch (accuracy = structure and flag both right; the training figure
    over the epoch's batches as they were trained on, the held-out one after it, clean)."""

    epoch: int
    loss: float
    train_accuracy: float
    held_out_accuracy: float | None
    seconds: float


def augment_some(images: torch.Tensor, generator: torch.Generator, prob: float) -> torch.Tensor:
    """``common.augment`` on a random ``prob`` fraction of the (B, views, H, W) images
    (each view its own noise), the others unchanged; at ``prob`` 1 on all, drawing no
    selection."""
    out = augment_images(images, generator)
    if prob >= 1.0:
        return out
    chosen = torch.rand(images.shape[0], generator=generator, device=generator.device) < prob
    return torch.where(chosen.to(images.device).view(-1, 1, 1, 1), out, images)


def fingerprint(manifest: dict[str, Any]) -> dict[str, Any]:
    """The fields of a manifest that identify its data set."""
    named = (*SOURCE_KEYS, *SETTING_KEYS, SCENE_END_KEY)
    recorded = {k: manifest[k] for k in named if k in manifest}
    return {**{k: manifest.get(k) for k in FINGERPRINT_KEYS}, **recorded}


def trained_on(recorded: Any, manifest: dict[str, Any]) -> bool:
    """Whether the data fingerprint a classifier ``recorded`` is the manifest's; a record
    from before sources or settings were fingerprinted matches on the fields it has."""
    return _matches(recorded, manifest, ())


def same_collection(recorded: Any, manifest: dict[str, Any]) -> bool:
    """Whether the manifest is a run of the collection a classifier ``recorded``, of any
    length: the same fingerprint but for its pairs and scenes."""
    return _matches(recorded, manifest, LENGTH_KEYS)


def _matches(recorded: Any, manifest: dict[str, Any], ignored: tuple[str, ...]) -> bool:
    if not isinstance(recorded, dict) or not set(FINGERPRINT_KEYS) <= recorded.keys():
        return False
    both = (fingerprint(manifest), recorded)
    ours, theirs = ({**SETTING_BEFORE, **d, SCENE_END_KEY: scene_end(d)} for d in both)
    return all(
        ours.get(k) == v
        for k, v in theirs.items()
        if k not in ignored and (k in ours or k not in SETTING_KEYS)
    )


def held_out_mask(scenes: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """True for the pairs of a seeded ``fraction`` of the scenes (at least one scene when
    ``fraction`` > 0 and there are two or more scenes)."""
    unique = np.unique(scenes)
    count = round(fraction * len(unique))
    if fraction > 0 and len(unique) > 1:
        count = min(max(count, 1), len(unique) - 1)
    chosen = np.random.default_rng([seed, 2]).choice(unique, size=count, replace=False)
    return np.isin(scenes, chosen)


def scene_split(scenes: np.ndarray, options: TrainOptions) -> tuple[np.ndarray, np.ndarray]:
    """(trained-on, held-out) row masks: the held-out rows are ``held_out_mask``'s, the
    trained-on ones those of a ``train_fraction`` share (at least one scene when there is
    one) of the other scenes. A share is a prefix of one seeded order of those scenes, so
    with one seed a smaller share lies inside a larger."""
    held = held_out_mask(scenes, options.held_out, options.seed)
    if options.train_fraction == 1.0:
        return ~held, held
    rest = np.random.default_rng([options.seed, 5]).permutation(np.unique(scenes[~held]))
    count = max(1, round(options.train_fraction * len(rest)))
    return np.isin(scenes, rest[:count]), held


def trainable_split(pairs: Pairs, options: TrainOptions) -> tuple[np.ndarray, np.ndarray]:
    """``scene_split``'s row masks, or ValueError when there is nothing to train on or the
    options need what the data lack."""
    train_rows, test_rows = scene_split(pairs.scenes, options)
    if not train_rows.any():
        raise ValueError("no training pairs outside the held-out scenes")
    if options.late_fusion and pairs.views == 1:
        raise ValueError("late fusion joins two views: it needs data with the cross view")
    return train_rows, test_rows


def state_accuracy(pairs: Pairs, structures: np.ndarray, flags: np.ndarray) -> float:
    """Fraction of pairs whose predicted structure and flag are both right."""
    if not len(pairs):
        return float("nan")
    return float(np.mean((structures == pairs.structures) & (flags == pairs.flags)))


def train_classifier(
    pairs: Pairs,
    graph: GoalGraph,
    options: TrainOptions,
    device: torch.device,
    on_batch: Callable[[int, int, float], None] | None = None,
    on_epoch: Callable[[EpochRecord], None] | None = None,
) -> tuple[SideViewNet, list[EpochRecord]]:
    """Train a classifier on the trained-on pairs of ``scene_split``. ``on_batch`` gets
    (epoch, batches done in it, batch loss) and ``on_epoch`` each record."""
    torch.manual_seed(options.seed)
    train_rows, test_rows = trainable_split(pairs, options)
    train, test = pairs.take(train_rows), pairs.take(test_rows)
    model = SideViewNet(len(graph), options.width, pairs.views, options.late_fusion).to(device)
    optimizer = torch.optim.Adam(model.parameters(), lr=options.lr)
    batches_per_epoch = -(-len(train) // options.batch_size)
    schedule = lr_schedule(optimizer, options.lr_schedule, options.epochs * batches_per_epoch)
    images = torch.from_numpy(train.images).to(device)
    structures = torch.from_numpy(train.structures.astype(np.int64)).to(device)
    flags = torch.from_numpy(train.flags.astype(np.int64)).to(device)
    test_images = torch.from_numpy(test.images).to(device)
    order_rng = np.random.default_rng([options.seed, 3])
    noise = torch.Generator(device=device).manual_seed(options.seed)
    history: list[EpochRecord] = []
    for epoch in range(1, options.epochs + 1):
        start, total, batches, correct = time.perf_counter(), 0.0, 0, 0
        model.train()
        order = torch.from_numpy(order_rng.permutation(len(train))).to(device)
        for first in range(0, len(train), options.batch_size):
            rows = order[first : first + options.batch_size]
            x, targets = to_input(images[rows]), structures[rows]
            if options.augment:
                x = augment_some(x, noise, options.augment_prob)
            with forward_precision(options.precision, device):
                logits = tuple(output.float() for output in model(x))
            loss = loss_fn(logits, targets, flags[rows])
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            schedule.step()
            right = (logits[0].argmax(1) == targets) & (logits[1].argmax(1) == flags[rows])
            correct += int(right.sum())
            value = loss.item()
            total, batches = total + value, batches + 1
            if on_batch is not None:
                on_batch(epoch, batches, value)
        train_acc = correct / len(train)
        test_acc = state_accuracy(test, *predict(model, test_images)) if len(test) else None
        record = EpochRecord(
            epoch, total / batches, train_acc, test_acc, time.perf_counter() - start
        )
        history.append(record)
        if on_epoch is not None:
            on_epoch(record)
    return model, history


def lr_schedule(
    optimizer: torch.optim.Optimizer, kind: LrSchedule, total_batches: int
) -> torch.optim.lr_scheduler.LRScheduler:
    """The per-batch learning-rate schedule of the module docstring."""
    if kind == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, T_max=total_batches)
    return torch.optim.lr_scheduler.ConstantLR(optimizer, factor=1.0, total_iters=0)


def checkpoint_meta(
    manifest: dict[str, Any], options: TrainOptions, history: list[EpochRecord]
) -> dict[str, Any]:
    """What a classifier checkpoint records besides its weights."""
    return {
        "graph": manifest["graph"],
        "objects": manifest["objects"],
        "side_supersample": side_supersample(manifest),
        "cross_view": has_cross_view(manifest),
        "data": fingerprint(manifest),
        "options": asdict(options),
        "history": [asdict(r) for r in history],
    }
