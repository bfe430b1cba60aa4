"""The side-view classifier: a small CNN from a 72x72 depth image (or two) to (structure, flag).

Two heads over one trunk: a structure head over every structure of the graph (the index
the privileged abstraction gives, flagged or not) and a two-way flag head. Two heads
rather than one over structure x flag because the flag is a property of the scene (clutter,
a block over the edge) that does not change the layers read below it; one joint head
would double the classes and split the rare flagged examples over them. The loss is the
sum of the two cross-entropies; the prediction is the argmax of each.

Trunk: three stages of (3x3 conv + ReLU, 3x3 stride-2 conv + ReLU) with ``width``,
2x and 4x channels (72 -> 36 -> 18 -> 9), then a 128-unit hidden layer over the
flattened 9x9 map (positions matter: a left cube is not a right cube). Input: the stored
side view (uint8) over 0..``IMAGE_MAX_M`` scaled to 0..1. With ``views`` 2 the input is
the side view and the cross view (``heightmap.cross_view``): the cross view reads across
what the side view reads as depth, so a block's place along the side view's axis, which
the side view sees only as a depth level, shows as an edge's position. By default (early
fusion) the two are input channels of the first conv: their rows, at the same heights,
align. With ``late_fusion`` each view goes through the convolutions alone (the same
weights) and the hidden layer reads both views' 9x9 maps, so it has twice the inputs.

The convolutions run channels-last (the layout oneDNN's CPU kernels are fastest in), as
the Q-network's do; the layout changes no result beyond float rounding.

Checkpoints are a plain dict of tensors and JSON values (``save_classifier``), loaded with
``torch.load(weights_only=True)``. A checkpoint whose net has one of the ``RETIRED``
options on, or trained on 16-bit data (a retired collection option), is refused.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from common.atomic_file import atomic_write
from common.episode import quantize
from common.goal_graph import AbstractState, GoalGraph, novel_graph
from common.torch_file import load_plain
from services.abstraction.dataset import (
    IMAGE_MAX_M,
    IMAGE_SIZE,
    check_depth_bits,
    image_shape,
    image_views,
    side_supersample,
)
from services.blocks.heightmap import checked_supersample

FORMAT = 1
KIND = "gspl-abstraction-classifier"
RETIRED = {
    "batch_norm": False,
    "layer_head": None,
    "depth_octaves": 0,
    "coordinates": False,
    "margin_head": False,
}
"""Checkpoint fields of net options this code no longer has, each with its value when off."""


class SideViewNet(nn.Module):
    """The CNN of the module docstring; ``forward`` gives (structure logits, flag logits)."""

    def __init__(
        self, num_structures: int, width: int = 16, views: int = 1, late_fusion: bool = False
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
        self.num_structures, self.width = num_structures, width
        self.views, self.late_fusion = views, late_fusion
        layers: list[nn.Module] = []
        channels = 1 if late_fusion else views
        for out in (width, 2 * width, 4 * width):
            for source, stride in ((channels, 1), (out, 2)):
                layers += [nn.Conv2d(source, out, 3, stride, padding=1), nn.ReLU()]
            channels = out
        side, maps = IMAGE_SIZE // 8, views if late_fusion else 1
        self.trunk = nn.Sequential(
            *layers, nn.Flatten(), nn.Linear(maps * channels * side * side, 128), nn.ReLU()
        )
        self._convs = len(layers)
        self.structure_head = nn.Linear(128, num_structures)
        self.flag_head = nn.Linear(128, 2)
        self.to(memory_format=torch.channels_last)

    def forward(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(structure logits, flag logits) of (N, views, H, W) images in 0..1."""
        if images.dim() != 4 or images.shape[1] != self.views:
            raise ValueError(
                f"the net reads (N, {self.views}, H, W) images, got {tuple(images.shape)}"
            )
        n = images.shape[0]
        # late: every view through the convolutions alone; early: the views as channels
        x = images.flatten(0, 1).unsqueeze(1) if self.late_fusion else images
        maps = self.trunk[: self._convs](x.contiguous(memory_format=torch.channels_last))
        h = self.trunk[self._convs :](maps.reshape(n, -1, *maps.shape[2:]))
        return self.structure_head(h), self.flag_head(h)


def to_input(images: torch.Tensor) -> torch.Tensor:
    """uint8 stored images, (N, 72, 72) of one view or (N, 2, 72, 72) of two -> float
    (N, views, 72, 72) in 0..1 (same device)."""
    shapes = (image_shape(1), image_shape(2))
    if images.dtype != torch.uint8 or tuple(images.shape[1:]) not in shapes:
        raise ValueError(
            f"images must be uint8 (N, {IMAGE_SIZE}, {IMAGE_SIZE}) or"
            f" (N, 2, {IMAGE_SIZE}, {IMAGE_SIZE}), got {images.dtype} {tuple(images.shape)}"
        )
    stacked = images.unsqueeze(1) if images.dim() == 3 else images
    return stacked.float().div_(255.0)


def loss_fn(
    outputs: tuple[torch.Tensor, torch.Tensor], structures: torch.Tensor, flags: torch.Tensor
) -> torch.Tensor:
    """Cross-entropy of the structure head plus that of the flag head."""
    ce = nn.functional.cross_entropy
    return ce(outputs[0], structures) + ce(outputs[1], flags)


@torch.no_grad()
def predict(
    model: SideViewNet,
    images: torch.Tensor,
    transform: Callable[[torch.Tensor], torch.Tensor] | None = None,
    batch: int = 512,
) -> tuple[np.ndarray, np.ndarray]:
    """(structures int64, flags bool) for stored images (``to_input``'s) on the model's
    device, in batches, each passed through ``transform`` first when given."""
    model.eval()
    structures, flags = [], []
    for start in range(0, len(images), batch):
        x = to_input(images[start : start + batch])
        logits = model(x if transform is None else transform(x))
        structures.append(logits[0].argmax(1).cpu())
        flags.append(logits[1].argmax(1).cpu().bool())
    if not structures:
        return np.zeros(0, np.int64), np.zeros(0, np.bool_)
    return torch.cat(structures).numpy(), torch.cat(flags).numpy()


class LearnedAbstraction:
    """A trained classifier as the abstraction function (``StateClassifier`` of
    ``services.abstraction.learned_env``): side views in metres (with the cross view when
    the net reads two views), rendered with ``supersample`` rays per pixel side as its
    training data were, -> abstract states."""

    def __init__(self, model: SideViewNet, device: torch.device, supersample: int) -> None:
        checked_supersample(supersample)
        self.model, self.device = model.to(device).eval(), device
        self.supersample = supersample
        self.cross_view = model.views == 2

    def predict(self, images: np.ndarray) -> list[AbstractState]:
        """States for (N, 72, 72) float depths in metres, or (N, 2, 72, 72) with the cross
        view, quantised as the data were."""
        stored = torch.from_numpy(quantize(images, IMAGE_MAX_M)).to(self.device)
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
    for name, off in RETIRED.items():
        if payload.get(name, off) != off:
            raise ValueError(f"{path}: a net with {name} {payload[name]!r}, an option retired")
    views = payload.get("views", 1)  # absent before the option existed
    late_fusion = payload.get("late_fusion", False)  # absent before the option existed
    try:
        model = SideViewNet(
            int(payload["num_structures"]), int(payload["width"]), views, late_fusion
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
        check_depth_bits(meta)
        trained_views = image_views(meta)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    if trained_views != views:
        raise ValueError(f"{path}: the net reads {views} view(s), its data had {trained_views}")
    return model.to(device).eval(), meta


def open_learned_abstraction(
    path: Path, device: torch.device, graph: GoalGraph | None = None
) -> tuple[LearnedAbstraction, GoalGraph]:
    """The classifier at ``path`` as an abstraction that renders as its training data were,
    and its graph: ``graph``, which its structure head must fit, or else the graph of the
    objects it was trained on; ValueError or FileNotFoundError naming the file."""
    net, meta = load_classifier(path, device, None if graph is None else len(graph))
    if graph is None:
        objects = meta.get("objects", "")  # absent before checkpoints recorded it: none
        if not isinstance(objects, str):
            raise ValueError(f"{path}: objects must be a string of letters, got {objects!r}")
        graph = novel_graph(objects)
        if net.num_structures != len(graph):
            raise ValueError(
                f"{path}: {net.num_structures} structures, its objects' graph has {len(graph)}"
            )
    classifier = LearnedAbstraction(net, device, side_supersample(meta))
    return classifier, graph
