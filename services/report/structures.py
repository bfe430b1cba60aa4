"""Pictures of goal structures, each built once by the scripted oracle in PyBullet
(DIRECT, headless) and cached as ``<folder>/<goal name>.png``; a contact sheet of them.

Every picture uses the same crop of ``BlockEnv.render_rgb``'s fixed camera, framing the
platform and a five-block tower, so structures are shown at one scale.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure
from PIL import Image

from common.goal_graph import GoalGraph

FRAME = (480, 360)
"""Width and height of the rendered frame."""
CROP = (136, 64, 352, 280)
"""Left, top, right, bottom of the crop kept from the frame (216 x 216 pixels)."""


@dataclass(frozen=True)
class StructureImage:
    """The picture of one goal: ``built`` is False when the oracle failed to build it (the
    picture then shows what it reached and is not cached, so a refresh tries again)."""

    goal: int
    name: str
    path: Path
    built: bool
    cached: bool


def image_path(folder: Path, name: str) -> Path:
    """Where the cached picture of the goal ``name`` lives."""
    return folder / f"{name}.png"


def render_structures(
    graph: GoalGraph, goals: Sequence[int], folder: Path, seed: int = 0
) -> list[StructureImage]:
    """A picture of each goal, built once (in ``goals`` order); cached pictures are kept."""
    folder.mkdir(parents=True, exist_ok=True)
    images: dict[int, StructureImage] = {}
    for goal in goals:
        path = image_path(folder, graph.name(goal))
        if path.is_file():
            images[goal] = StructureImage(goal, graph.name(goal), path, True, True)
    todo = [g for g in goals if g not in images]
    if todo:
        from services.blocks.env import BlockEnv
        from services.blocks.oracle import Oracle

        with BlockEnv(graph, seed=seed) as env:
            oracle = Oracle(env)
            for goal in todo:
                name = graph.name(goal)
                built = oracle.run(goal).success
                path = image_path(folder, name) if built else folder / f"{name}.failed.png"
                Image.fromarray(env.render_rgb(*FRAME)).crop(CROP).save(path)
                images[goal] = StructureImage(goal, name, path, built, False)
    return [images[g] for g in goals]


def contact_sheet(images: Sequence[StructureImage], path: Path, columns: int = 8) -> Path:
    """Write one PNG of all pictures in a grid, each captioned with its goal name."""
    if not images:
        raise ValueError("contact_sheet needs at least one picture")
    cols = min(columns, len(images))
    rows = math.ceil(len(images) / cols)
    fig = Figure(figsize=(1.9 * cols, 2.05 * rows + 0.5), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, image in zip(axes, images, strict=False):
        ax.imshow(np.asarray(Image.open(image.path)))
        caption = image.name if image.built else f"{image.name}\n(oracle failed)"
        ax.set_title(caption, fontsize=9, family="monospace")
    for ax in axes:
        ax.set_axis_off()
    fig.suptitle("Goal structures, built by the scripted oracle in PyBullet")
    fig.savefig(path, dpi=100)
    return path
