"""The side-view classifier: a small CNN from a 72x72 depth image (or two) to (structure, flag).

Two heads over one trunk: a structure head over every structure of the graph (the index
the privileged abstraction gives, flagged or not) and a two-way flag head. Two heads
rather than one over structure x flag because the flag is a property of the scene (clutter,
a block over the edge) that does not change the layers read below it; one joint head
would double the classes and split the rare flagged examples over them. The loss is the
sum of the two cross-entropies; the prediction is the argmax of each.

Trunk: three stages of (3x3 conv + ReLU, 3x3 stride-2 conv + ReLU) with ``width``,
2x and 4x channels (72 -> 36 -> 18 -> 9), then a 128-unit hidden layer over the
flattened 9x9 map (positions matter: a left cube is not a right cube). With
``batch_norm`` every conv is followed by batch normalisation (the conv then has no bias)
before its ReLU. With a ``layer_head`` of (H, K) a third, auxiliary head gives K-way logits
for each of the H layers (``GoalGraph.layer_table``: the layer's type, or none above the
top); it is trained on and never predicts, so structures that share a layer also share
what is learned about reading it. Input: the stored side view (uint8, or uint16 for
16-bit data) over 0..``IMAGE_MAX_M`` scaled to 0..1, so one network reads either. With
``views`` 2 the input is the side view and the cross view (``heightmap.cross_view``): the
cross view reads across what the side view reads as depth, so a block's place along the
side view's axis, which the side view sees only as a depth level, shows as an edge's
position. By default (early fusion) the two are input channels of the first conv: their
rows, at the same heights, align. With ``late_fusion`` each view goes through the
convolutions alone (the same weights; with ``batch_norm`` its statistics pool both views)
and the hidden layer reads both views' 9x9 maps, so it has twice the inputs.

With ``depth_octaves`` n > 0 the first conv also sees Fourier features of each pixel's
depth d (metres): sin and cos of 2 pi d / P for the n periods P = 48 mm, 24 mm, ... halving
(``depth_periods``). A position across the view shows as an edge pixel's partial coverage,
a centimetres-deep step, so a millimetre across moves a pixel by about a tenth of the input
range; a millimetre along the depth axis moves it by 1/120 of it. The features give a depth
shift the gain of a shift across: at P = 6 mm a millimetre turns the phase by a sixth of a
turn (with two views, for each view). They are computed in ``forward``, after any
augmentation, so noise shifts their phase as it shifts the depth. With ``coordinates`` the
first conv also sees each pixel's column and row scaled to 0..1 (CoordConv): a conv is
blind to where it is, and a rule such as a block over the platform's left edge is a
threshold on a position across the view. With ``margin_head`` a last auxiliary output
(after the layer head's) regresses how far the scene's reading sits from a rule's boundary
(``Reading.margin_m``, in centimetres, clipped at ``MARGIN_CLIP_M``), with an L1 loss: a
label says only which side of every threshold a scene is on, the margin says how far, so
every pair, not only those that straddle a threshold, teaches the trunk to measure the
lengths the rules test. Like the layer head it is trained on; ``predict_all`` reports its
margins, and the structure and flag are read as without it.

The convolutions run channels-last (the layout oneDNN's CPU kernels are fastest in), as
the Q-network's do; the layout changes no result beyond float rounding.

Checkpoints are a plain dict of tensors and JSON values (``save_classifier``), loaded with
``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from common.atomic_file import atomic_write
from common.episode import quantize
from common.goal_graph import AbstractState
from common.torch_file import load_plain
from services.abstraction.dataset import (
    DEPTH_BITS,
    IMAGE_MAX_M,
    IMAGE_SIZE,
    checked_depth_bits,
    depth_bits,
    image_shape,
    image_views,
    side_supersample,
)
from services.blocks.heightmap import checked_supersample

FORMAT = 1
KIND = "gspl-abstraction-classifier"
COARSEST_PERIOD_M = 0.048  # of the depth Fourier features; each next octave halves it
MAX_DEPTH_OCTAVES = 8  # the finest period then 0.375 mm, below an 8-bit level (0.47 mm)
MARGIN_CLIP_M = 0.01  # the margin head's target: the margin up to this (farther is far)


def depth_periods(octaves: int) -> list[float]:
    """The ``octaves`` periods (metres) of the depth Fourier features, coarsest first."""
    if type(octaves) is not int or not 0 <= octaves <= MAX_DEPTH_OCTAVES:
        raise ValueError(f"depth_octaves must be an int in 0..{MAX_DEPTH_OCTAVES}, got {octaves!r}")
    return [COARSEST_PERIOD_M / 2**k for k in range(octaves)]


class SideViewNet(nn.Module):
    """The CNN of the module docstring; ``forward`` gives (structure logits, flag logits),
    then the outputs of the auxiliary heads it has."""

    def __init__(
        self,
        num_structures: int,
        width: int = 16,
        batch_norm: bool = False,
        layer_head: tuple[int, int] | None = None,
        depth_octaves: int = 0,
        coordinates: bool = False,
        margin_head: bool = False,
        views: int = 1,
        late_fusion: bool = False,
    ) -> None:
        super().__init__()
        image_shape(views)  # ValueError naming the argument unless 1 or 2
        if not isinstance(late_fusion, bool):
            raise ValueError(f"late_fusion must be a bool, got {late_fusion!r}")
        if late_fusion and views == 1:
            raise ValueError("late_fusion needs two views, the net reads one")
        if num_structures < 1 or width < 1:
            raise ValueError(
                f"num_structures and width must be >= 1, got {num_structures}, {width}"
            )
        if layer_head is not None and (len(layer_head) != 2 or min(layer_head) < 1):
            raise ValueError(f"layer_head must be (layers, classes) >= 1, got {layer_head}")
        self.num_structures, self.width, self.batch_norm = num_structures, width, batch_norm
        self.layer_head = None if layer_head is None else (int(layer_head[0]), int(layer_head[1]))
        if not isinstance(coordinates, bool) or not isinstance(margin_head, bool):
            raise ValueError(
                f"coordinates and margin_head must be bools, got {coordinates!r}, {margin_head!r}"
            )
        self.depth_octaves, self.coordinates, self.views = depth_octaves, coordinates, views
        self.late_fusion = late_fusion
        periods = depth_periods(depth_octaves)
        if periods:  # radians per unit of the 0..1 input, moving with the model's device
            frequencies = [2 * math.pi * IMAGE_MAX_M / p for p in periods]
            self.register_buffer("frequencies", torch.tensor(frequencies), persistent=False)
        if coordinates:
            ramp = torch.linspace(0.0, 1.0, IMAGE_SIZE)
            grid = torch.stack(
                (ramp.view(1, -1).expand(IMAGE_SIZE, -1), ramp.view(-1, 1).expand(-1, IMAGE_SIZE))
            )
            self.register_buffer("grid", grid.unsqueeze(0), persistent=False)  # (1, 2, H, W)
        layers: list[nn.Module] = []
        per_view = 1 + 2 * depth_octaves  # a view's depth and its Fourier features
        channels = (per_view if late_fusion else views * per_view) + 2 * coordinates
        for out in (width, 2 * width, 4 * width):
            for source, stride in ((channels, 1), (out, 2)):
                layers.append(nn.Conv2d(source, out, 3, stride, padding=1, bias=not batch_norm))
                layers += [nn.BatchNorm2d(out), nn.ReLU()] if batch_norm else [nn.ReLU()]
            channels = out
        side, maps = IMAGE_SIZE // 8, views if late_fusion else 1
        self.trunk = nn.Sequential(
            *layers, nn.Flatten(), nn.Linear(maps * channels * side * side, 128), nn.ReLU()
        )
        self._convs = len(layers)
        self.structure_head = nn.Linear(128, num_structures)
        self.flag_head = nn.Linear(128, 2)
        if self.layer_head is not None:
            self.layers_head = nn.Linear(128, self.layer_head[0] * self.layer_head[1])
        self.margin_head = margin_head
        if margin_head:
            self.margins_head = nn.Linear(128, 1)
        self.to(memory_format=torch.channels_last)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(structure logits, flag logits), then (B, H, K) layer logits with a layer head,
        then (B,) margins in centimetres with a margin head."""
        if images.dim() != 4 or images.shape[1] != self.views:
            raise ValueError(
                f"the net reads (N, {self.views}, H, W) images, got {tuple(images.shape)}"
            )
        n = images.shape[0]
        x = images.unsqueeze(2)  # (N, views, channels of a view, H, W)
        if self.depth_octaves:  # the depth, the sine of every octave, then every cosine
            phases = x * self.frequencies.view(1, 1, -1, 1, 1)
            x = torch.cat((x, phases.sin(), phases.cos()), dim=2)
        # late: every view through the convolutions alone; early: the views' channels stacked
        x = x.flatten(0, 1) if self.late_fusion else x.flatten(1, 2)
        if self.coordinates:
            x = torch.cat((x, self.grid.expand(x.shape[0], -1, -1, -1)), dim=1)
        maps = self.trunk[: self._convs](x.contiguous(memory_format=torch.channels_last))
        h = self.trunk[self._convs :](maps.reshape(n, -1, *maps.shape[2:]))
        outputs: tuple[torch.Tensor, ...] = (self.structure_head(h), self.flag_head(h))
        if self.layer_head is not None:
            outputs += (self.layers_head(h).view(-1, *self.layer_head),)
        if self.margin_head:
            outputs += (self.margins_head(h).squeeze(1),)
        return outputs


_LEVELS = {torch.uint8: 255.0, torch.uint16: 65535.0}


def to_input(images: torch.Tensor) -> torch.Tensor:
    """uint8 or uint16 stored images, (N, 72, 72) of one view or (N, 2, 72, 72) of two ->
    float (N, views, 72, 72) in 0..1 (same device)."""
    shapes = (image_shape(1), image_shape(2))
    if images.dtype not in _LEVELS or tuple(images.shape[1:]) not in shapes:
        raise ValueError(
            f"images must be uint8 or uint16 (N, {IMAGE_SIZE}, {IMAGE_SIZE}) or"
            f" (N, 2, {IMAGE_SIZE}, {IMAGE_SIZE}), got {images.dtype} {tuple(images.shape)}"
        )
    stacked = images.unsqueeze(1) if images.dim() == 3 else images
    return stacked.float().div_(_LEVELS[images.dtype])


def margin_target(margins_m: torch.Tensor) -> torch.Tensor:
    """The margin head's target for readings' margins in metres (inf where no test ran):
    centimetres, clipped at ``MARGIN_CLIP_M``."""
    return margins_m.clamp(max=MARGIN_CLIP_M) * 100.0


def loss_fn(
    outputs: tuple[torch.Tensor, ...],
    structures: torch.Tensor,
    flags: torch.Tensor,
    layers: torch.Tensor | None = None,
    margins_m: torch.Tensor | None = None,
) -> torch.Tensor:
    """Cross-entropy of the structure head plus that of the flag head; with a layer head,
    plus its cross-entropy averaged over the layers against ``layers`` (B, H); with a
    margin head, plus its L1 error against ``margin_target(margins_m)``."""
    ce = nn.functional.cross_entropy
    loss = ce(outputs[0], structures) + ce(outputs[1], flags)
    auxiliary = list(outputs[2:])
    targets = [t for t in (layers, margins_m) if t is not None]
    if len(auxiliary) != len(targets):
        raise ValueError(
            f"{len(auxiliary)} auxiliary outputs for {len(targets)} targets: a layer head "
            "needs layer targets, a margin head margin targets"
        )
    if layers is not None:
        logits = auxiliary.pop(0)
        if logits.dim() != 3:
            raise ValueError(f"layer logits must be (B, H, K), got {tuple(logits.shape)}")
        loss = loss + ce(logits.flatten(0, 1), layers.flatten())
    if margins_m is not None:
        margins = auxiliary.pop(0)
        if margins.shape != margins_m.shape:
            raise ValueError(f"margins {tuple(margins.shape)} for targets {tuple(margins_m.shape)}")
        loss = loss + nn.functional.l1_loss(margins, margin_target(margins_m))
    return loss


@dataclass(frozen=True)
class Predictions:
    """What a classifier reads from stored images: structures (int64), flags (bool) and,
    with a margin head, margins (float32, metres; ``margin_target``'s scale undone)."""

    structures: np.ndarray
    flags: np.ndarray
    margins: np.ndarray | None


@torch.no_grad()
def predict_all(
    model: SideViewNet,
    images: torch.Tensor,
    transform: Callable[[torch.Tensor], torch.Tensor] | None = None,
    batch: int = 512,
) -> Predictions:
    """``Predictions`` for stored images (``to_input``'s) on the model's device, in one
    pass of batches, each passed through ``transform`` first when given."""
    model.eval()
    structures, flags, margins = [], [], []
    for start in range(0, len(images), batch):
        x = to_input(images[start : start + batch])
        outputs = model(x if transform is None else transform(x))
        structures.append(outputs[0].argmax(1).cpu())
        flags.append(outputs[1].argmax(1).cpu().bool())
        if model.margin_head:
            margins.append(outputs[-1].cpu() / 100.0)
    if not structures:
        empty = np.zeros(0, np.float32) if model.margin_head else None
        return Predictions(np.zeros(0, np.int64), np.zeros(0, np.bool_), empty)
    return Predictions(
        torch.cat(structures).numpy(),
        torch.cat(flags).numpy(),
        torch.cat(margins).numpy() if model.margin_head else None,
    )


def predict(
    model: SideViewNet,
    images: torch.Tensor,
    transform: Callable[[torch.Tensor], torch.Tensor] | None = None,
    batch: int = 512,
) -> tuple[np.ndarray, np.ndarray]:
    """(structures int64, flags bool) of ``predict_all``."""
    read = predict_all(model, images, transform, batch)
    return read.structures, read.flags


class LearnedAbstraction:
    """A trained classifier as the abstraction function (``StateClassifier`` of
    ``services.abstraction.learned_env``): side views in metres (with the cross view when
    the net reads two views), rendered with ``supersample`` rays per pixel side and stored
    with ``bits`` depth bits as its training data were, -> abstract states."""

    def __init__(
        self, model: SideViewNet, device: torch.device, supersample: int, bits: int = 8
    ) -> None:
        checked_supersample(supersample)
        self.model, self.device = model.to(device).eval(), device
        self.supersample, self.dtype = supersample, DEPTH_BITS[checked_depth_bits(bits)].type
        self.cross_view = model.views == 2

    def predict(self, images: np.ndarray) -> list[AbstractState]:
        """States for (N, 72, 72) float depths in metres, or (N, 2, 72, 72) with the cross
        view, quantised as the data were."""
        stored = torch.from_numpy(quantize(images, IMAGE_MAX_M, self.dtype)).to(self.device)
        structures, flags = predict(self.model, stored)
        return [AbstractState(int(s), bool(f)) for s, f in zip(structures, flags, strict=True)]


def save_classifier(path: Path, model: SideViewNet, meta: dict[str, Any]) -> None:
    """Write weights and JSON-able ``meta`` as a plain dict, atomically."""
    json.dumps(meta)  # raises TypeError for anything weights-only loading could not restore
    payload = {
        "kind": KIND,
        "format": FORMAT,
        "num_structures": model.num_structures,
        "width": model.width,
        "batch_norm": model.batch_norm,
        "layer_head": None if model.layer_head is None else list(model.layer_head),
        "depth_octaves": model.depth_octaves,
        "coordinates": model.coordinates,
        "margin_head": model.margin_head,
        "views": model.views,
        "late_fusion": model.late_fusion,
        "weights": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "meta": meta,
    }
    atomic_write(path, lambda f: torch.save(payload, f))


def load_classifier(
    path: Path, device: torch.device, num_structures: int | None = None
) -> tuple[SideViewNet, dict[str, Any]]:
    """The classifier and its ``meta`` from ``save_classifier``'s file (weights only);
    FileNotFoundError or ValueError naming the file, also when ``num_structures`` is given
    and the classifier's structure head has another size."""
    payload = load_plain(path, "classifier checkpoint")
    if not isinstance(payload, dict) or payload.get("kind") != KIND:
        raise ValueError(f"{path}: not a {KIND} checkpoint")
    if payload.get("format") != FORMAT:
        raise ValueError(f"{path}: format {payload.get('format')!r}, expected {FORMAT}")
    batch_norm = payload.get("batch_norm", False)  # absent before the option existed
    if not isinstance(batch_norm, bool):
        raise ValueError(f"{path}: batch_norm must be a bool, got {batch_norm!r}")
    layer_head = payload.get("layer_head")  # absent before the option existed
    if layer_head is not None and not (
        isinstance(layer_head, list)
        and len(layer_head) == 2
        and all(type(n) is int for n in layer_head)
    ):
        raise ValueError(
            f"{path}: layer_head must be null or [layers, classes], got {layer_head!r}"
        )
    octaves = payload.get("depth_octaves", 0)  # absent before the option existed
    try:
        depth_periods(octaves)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    views = payload.get("views", 1)  # absent before the option existed
    try:
        image_shape(views)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    flags = {}
    for name in ("coordinates", "margin_head", "late_fusion"):
        flags[name] = payload.get(name, False)  # absent before the option existed
        if not isinstance(flags[name], bool):
            raise ValueError(f"{path}: {name} must be a bool, got {flags[name]!r}")
    try:
        model = SideViewNet(
            int(payload["num_structures"]),
            int(payload["width"]),
            batch_norm,
            None if layer_head is None else (layer_head[0], layer_head[1]),
            octaves,
            flags["coordinates"],
            flags["margin_head"],
            views,
            flags["late_fusion"],
        )
        model.load_state_dict(payload["weights"])
    except (KeyError, TypeError, ValueError, RuntimeError) as exc:
        raise ValueError(f"{path}: the classifier's weights do not fit: {exc}") from None
    if num_structures is not None and model.num_structures != num_structures:
        raise ValueError(
            f"{path}: classifies {model.num_structures} structures, the graph has {num_structures}"
        )
    meta = payload.get("meta", {})
    if not isinstance(meta, dict):
        raise ValueError(f"{path}: meta is not a mapping")
    try:
        side_supersample(meta)
        depth_bits(meta)
        trained_views = image_views(meta)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    if trained_views != views:
        raise ValueError(f"{path}: the net reads {views} view(s), its data had {trained_views}")
    return model.to(device).eval(), meta
