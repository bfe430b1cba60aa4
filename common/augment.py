"""Depth-image augmentation, the paper's sim-to-real measure: Perlin noise, then Gaussian blur.

``augment`` adds to every image a 2-D Perlin (gradient) noise field scaled so that its
largest absolute value is exactly ``magnitude`` (0.05 of the image's range in the paper),
then blurs the image with a Gaussian whose sigma is drawn per image, uniformly from
0.5..1 pixels. Values are not clipped; the networks clip their inputs themselves.

The side-view classifier (``services.abstraction``) augments images normalised to 0..1;
``batch_augmenter`` augments the heightmaps of the Q-network's sampled batches
(``learner.heightmap_augment``), in metres, with the magnitude scaled to their range.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F

from common.batch import TensorBatch

PERLIN_MAGNITUDE = 0.05
"""Peak |noise| as a fraction of the image's value range."""
BLUR_SIGMA = (0.5, 1.0)
"""Range of the Gaussian blur's sigma, in pixels."""
PERLIN_CELLS = 4
"""Lattice cells of the Perlin noise across each image side."""

BatchAugment = Callable[[TensorBatch, int], TensorBatch]
"""Maps a sampled batch and the learner's update count to the batch the update sees."""


def _fade(t: torch.Tensor) -> torch.Tensor:
    return t * t * t * (t * (t * 6 - 15) + 10)


def perlin_noise(
    count: int,
    size: tuple[int, int],
    generator: torch.Generator,
    magnitude: float = PERLIN_MAGNITUDE,
    cells: int = PERLIN_CELLS,
) -> torch.Tensor:
    """``count`` fields (count, H, W) of 2-D Perlin noise on a ``cells`` x ``cells`` lattice of
    random unit gradients, each scaled to a peak |value| of ``magnitude``."""
    if cells < 1:
        raise ValueError(f"cells must be >= 1, got {cells}")
    device = generator.device
    angles = (
        2 * math.pi * torch.rand((count, cells + 1, cells + 1), generator=generator, device=device)
    )
    grads = torch.stack((angles.cos(), angles.sin()), dim=1)  # (count, 2, cells+1, cells+1)
    rows = torch.arange(size[0], device=device, dtype=torch.float32) * (cells / size[0])
    cols = torch.arange(size[1], device=device, dtype=torch.float32) * (cells / size[1])
    r0, c0 = rows.floor().long(), cols.floor().long()
    fr, fc = (rows - r0)[:, None], (cols - c0)[None, :]

    def corner(dr: int, dc: int) -> torch.Tensor:
        # each pixel's lattice corner, by two gathers along an axis (far cheaper on CPU
        # than one 2-D advanced index)
        g = grads.index_select(2, r0 + dr).index_select(3, c0 + dc)  # (count, 2, H, W)
        return g[:, 0] * (fr - dr) + g[:, 1] * (fc - dc)

    u, v = _fade(fr), _fade(fc)
    top = torch.lerp(corner(0, 0), corner(0, 1), v)
    bottom = torch.lerp(corner(1, 0), corner(1, 1), v)
    noise = torch.lerp(top, bottom, u)
    peak = noise.abs().amax(dim=(1, 2), keepdim=True).clamp_min(1e-12)
    return noise * (magnitude / peak)


def gaussian_blur(images: torch.Tensor, sigmas: torch.Tensor, max_sigma: float) -> torch.Tensor:
    """Blur each image of (B, 1, H, W) with its own sigma (B,) in pixels, none above
    ``max_sigma``: a separable Gaussian over 3 ``max_sigma``, with reflected borders (the
    bound sizes the kernel without reading the sigmas back from the device)."""
    b = images.shape[0]
    radius = max(1, math.ceil(3 * max_sigma))
    taps = torch.arange(-radius, radius + 1, device=images.device, dtype=images.dtype)
    kernel = torch.exp(-(taps[None, :] ** 2) / (2 * sigmas.to(images.dtype)[:, None] ** 2))
    kernel = kernel / kernel.sum(dim=1, keepdim=True)
    x = F.pad(images.reshape(1, b, *images.shape[2:]), (radius,) * 4, mode="reflect")
    x = F.conv2d(x, kernel.reshape(b, 1, -1, 1), groups=b)
    x = F.conv2d(x, kernel.reshape(b, 1, 1, -1), groups=b)
    return x.reshape(images.shape)


def augment(
    images: torch.Tensor,
    generator: torch.Generator,
    magnitude: float = PERLIN_MAGNITUDE,
    sigma_range: tuple[float, float] = BLUR_SIGMA,
) -> torch.Tensor:
    """Perlin noise of peak ``magnitude`` (in the images' units), then a Gaussian blur with
    sigma uniform in ``sigma_range``, per image of (B, C, H, W): each of the C channels is an
    image of its own (a view from another camera), with its own noise and blur, drawn in
    row-major order (so C = 1 draws as B images); a new tensor."""
    if images.ndim != 4:
        raise ValueError(f"images must be (B, C, H, W), got {tuple(images.shape)}")
    b, c, h, w = images.shape
    noise = perlin_noise(b * c, (h, w), generator, magnitude).to(images.dtype)
    lo, hi = sigma_range
    sigmas = lo + (hi - lo) * torch.rand(b * c, generator=generator, device=generator.device)
    flat = images.reshape(b * c, 1, h, w) + noise[:, None]
    return gaussian_blur(flat, sigmas.to(images.device), hi).reshape(images.shape)


def update_generator(seed: int, step: int, device: torch.device) -> torch.Generator:
    """A generator on ``device`` seeded from (``seed``, ``step``) alone, so a resumed run
    draws the same noise at the same step."""
    state = int(np.random.SeedSequence([seed, step]).generate_state(1, np.uint64)[0] >> 1)
    return torch.Generator(device=device).manual_seed(state)


def batch_augmenter(enabled: bool, heightmap_max_m: float, seed: int) -> BatchAugment:
    """The hook a learner applies to each sampled batch before its update: with
    ``enabled`` (``learner.heightmap_augment``), both heightmaps augmented with noise of
    peak ``PERLIN_MAGNITUDE * heightmap_max_m`` metres, drawn from (``seed``, update
    count); otherwise the batch unchanged."""
    if not enabled:
        return lambda batch, _: batch
    magnitude = PERLIN_MAGNITUDE * heightmap_max_m

    def apply(batch: TensorBatch, step: int) -> TensorBatch:
        g = update_generator(seed, step, batch.heightmap.device)
        both = augment(torch.cat([batch.heightmap, batch.next_heightmap]), g, magnitude)
        heightmap, next_heightmap = both.split(batch.heightmap.shape[0])
        return replace(batch, heightmap=heightmap, next_heightmap=next_heightmap)

    return apply
