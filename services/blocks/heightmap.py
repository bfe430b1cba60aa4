"""Exact orthographic depth images of convex blocks: the top-down heightmap, the side view
and the cross view.

Each block is a convex solid (``geometry.Shape``: faces as half-spaces), so a ray
``o + t d`` is inside it for t in [max lower bound, min upper bound] over the faces;
the first hit is that entry value. Only the pixels under a block's projected bounding
box are evaluated, in one vectorised numpy expression per block, which makes a
90x90 heightmap cost well under a millisecond (a 90x90 ``rayTestBatch`` costs about
10 ms and the paper's render about 4 ms). The static platform is rendered once per
view. The result is exact for boxes and prisms and within 0.13 mm for cylinders.

Heightmap: ``heightmap[px, py]`` is the height in metres of the highest surface at
pixel (px, py) of ``geometry`` (0 for the ground). Side view: a camera plane at
x = 0.545 m (1 cm in front of the platform) looking along +x; ``side[i, j]`` is the
distance in metres from that plane to the first surface (0 where a block reaches
through the plane), row i from the top (z = 0.18 m) down to the ground, column j
along y from -0.165 to 0.015 m (the platform with 3 cm on each side), 2.5 mm square
pixels; a ray that hits nothing within ``SIDE_FAR`` reads ``SIDE_FAR``. A side-view pixel
is the mean of ``SIDE_SUPERSAMPLE`` x ``SIDE_SUPERSAMPLE`` rays over its square
(``AreaSampledView``), as a sensor integrates depth over a pixel's area, so a block's edge
inside a pixel shows as a mixed value and the image places edges to better than a pixel;
with one ray per pixel an edge moves the image only when it crosses a pixel centre.

Cross view: the same camera turned a right angle, a plane at y = -0.145 m (1 cm before the
platform's near end) looking along +y; ``cross[i, j]`` is the distance from that plane, row i
as in the side view, column j along x from 0.505 to 0.685 m (the platform's centre +- 9 cm),
reading ``SIDE_FAR`` beyond 12 cm (the platform's last centimetre, where no block can rest).
What the side view sees as depth (x) it sees across, and the reverse.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from services.blocks import geometry as g

HEIGHTMAP_CAMERA_Z = 1.0
SIDE_SIZE = 72
SIDE_PLANE_X = g.PLATFORM_X[0] - 0.01
SIDE_FAR = 0.12
SIDE_Y0 = g.PLATFORM_Y[0] - 0.03
SIDE_TOP = 0.18
SIDE_RES = SIDE_TOP / SIDE_SIZE
CROSS_PLANE_Y = g.PLATFORM_Y[0] - 0.01
CROSS_X0 = g.PLATFORM_CENTER[0] - SIDE_SIZE * SIDE_RES / 2
SIDE_SUPERSAMPLE = 4  # rays per pixel side; see ``side_view``
SIDE_SUPERSAMPLE_MAX = 16
_PARALLEL = 1e-9

Patch = tuple[int, int, np.ndarray]
"""A solid's depth over a pixel block: first row, first column, depths."""


@dataclass(frozen=True)
class Solid:
    """A convex solid in the world frame: faces ``normals @ p <= offsets`` and its vertices."""

    normals: np.ndarray
    offsets: np.ndarray
    vertices: np.ndarray


def solid(kind: str, position: np.ndarray, rotation: np.ndarray) -> Solid:
    """A block of ``kind`` at a pose, as a world-frame solid."""
    s = g.shape(kind)
    normals = s.normals @ rotation.T
    offsets = s.offsets + normals @ position
    return Solid(normals, offsets, s.vertices @ rotation.T + position)


def platform_solid() -> Solid:
    """The static platform box."""
    centre = np.array([*g.PLATFORM_CENTER, g.PLATFORM_HALF[2]])
    half = np.array(g.PLATFORM_HALF)
    normals = np.vstack([np.eye(3), -np.eye(3)])
    offsets = np.concatenate([half, half]) + normals @ centre
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    return Solid(normals, offsets, centre + corners * half)


class OrthoView:
    """Parallel rays ``origin0 + i*step_a*a + j*step_b*b + t*d`` on an (n_a, n_b) grid."""

    def __init__(
        self,
        origin0: np.ndarray,
        axis_a: np.ndarray,
        axis_b: np.ndarray,
        step_a: float,
        step_b: float,
        shape: tuple[int, int],
        direction: np.ndarray,
        far: float,
        static: Iterable[Solid] = (),
    ) -> None:
        self.origin0 = np.asarray(origin0, dtype=float)
        self.axis_a, self.axis_b = np.asarray(axis_a, float), np.asarray(axis_b, float)
        self.step_a, self.step_b = step_a, step_b
        self.shape = shape
        self.direction = np.asarray(direction, dtype=float)
        self.far = far
        self._ia = np.arange(shape[0], dtype=float)
        self._ib = np.arange(shape[1], dtype=float)
        self._base = np.full(shape, far)
        self._base = self.render(static)

    def render(self, solids: Iterable[Solid]) -> np.ndarray:
        """Depth along the view direction to the first surface (float64, ``far`` on a miss)."""
        return self.compose(self.patch(s) for s in solids)

    def compose(self, patches: Iterable[Patch | None]) -> np.ndarray:
        """The static scene with ``patches`` drawn over it (nearest surface wins)."""
        depth = self._base.copy()
        for patch in patches:
            if patch is not None:
                a0, b0, block = patch
                region = depth[a0 : a0 + block.shape[0], b0 : b0 + block.shape[1]]
                np.minimum(region, block, out=region)
        return depth

    def patch(self, s: Solid) -> Patch | None:
        """The depth of one solid over the pixels its bounding box covers (None if none)."""
        rel = s.vertices - self.origin0
        ca = rel @ self.axis_a / self.step_a
        cb = rel @ self.axis_b / self.step_b
        a0, a1 = max(int(np.ceil(ca.min())), 0), min(int(np.floor(ca.max())), self.shape[0] - 1)
        b0, b1 = max(int(np.ceil(cb.min())), 0), min(int(np.floor(cb.max())), self.shape[1] - 1)
        if a0 > a1 or b0 > b1:
            return None
        n = s.normals
        nd = n @ self.direction
        # rhs[k, i, j] = offsets[k] - n_k . origin(i, j): the ray is inside face k iff t*nd <= rhs
        rhs = (
            (s.offsets - n @ self.origin0)[:, None, None]
            - ((n @ self.axis_a) * self.step_a)[:, None, None] * self._ia[None, a0 : a1 + 1, None]
            - ((n @ self.axis_b) * self.step_b)[:, None, None] * self._ib[None, None, b0 : b1 + 1]
        )
        up, down, flat = nd > _PARALLEL, nd < -_PARALLEL, np.abs(nd) <= _PARALLEL
        exit_t = (rhs[up] / nd[up, None, None]).min(axis=0) if up.any() else np.inf
        entry_t = (rhs[down] / nd[down, None, None]).max(axis=0)
        hit = (entry_t <= exit_t) & (exit_t >= 0.0)
        if flat.any():
            hit &= (rhs[flat] >= 0.0).all(axis=0)
        return a0, b0, np.where(hit, np.maximum(entry_t, 0.0), self.far)


def heightmap_view() -> OrthoView:
    """The 90x90 top-down view of the workspace (pixel convention of ``geometry``)."""
    return OrthoView(
        origin0=np.array([g.WORKSPACE_X[0], g.WORKSPACE_Y[0], HEIGHTMAP_CAMERA_Z]),
        axis_a=np.array([1.0, 0.0, 0.0]),
        axis_b=np.array([0.0, 1.0, 0.0]),
        step_a=g.RES,
        step_b=g.RES,
        shape=(g.IMAGE_SIZE, g.IMAGE_SIZE),
        direction=np.array([0.0, 0.0, -1.0]),
        far=HEIGHTMAP_CAMERA_Z,
        static=[platform_solid()],
    )


class AreaSampledView:
    """An ``OrthoView`` rendered at ``factor`` x ``factor`` rays per output pixel and averaged
    over each pixel's square: the depth a pixel reads is the mean over its area, as a real
    sensor integrates it, so an edge inside a pixel shows as a mixed value."""

    def __init__(self, fine: OrthoView, factor: int) -> None:
        if factor < 1 or fine.shape[0] % factor or fine.shape[1] % factor:
            raise ValueError(f"factor {factor} does not divide the fine shape {fine.shape}")
        self.fine, self.factor = fine, factor
        self.shape = (fine.shape[0] // factor, fine.shape[1] // factor)

    def render(self, solids: Iterable[Solid]) -> np.ndarray:
        """Mean depth over each pixel (float64, ``far`` where no ray hits)."""
        k = self.factor
        depth = self.fine.render(solids)
        return depth.reshape(self.shape[0], k, self.shape[1], k).mean(axis=(1, 3))


def checked_supersample(rays: object) -> int:
    """``rays`` (rays per side-view pixel side) when it is an integer in
    1..``SIDE_SUPERSAMPLE_MAX``, else ValueError."""
    if type(rays) is not int or not 1 <= rays <= SIDE_SUPERSAMPLE_MAX:
        raise ValueError(
            f"side_supersample must be an integer in 1..{SIDE_SUPERSAMPLE_MAX}, got {rays!r}"
        )
    return rays


def side_view(supersample: int = SIDE_SUPERSAMPLE) -> AreaSampledView:
    """The 72x72 side view of the platform (see the module docstring), each pixel the mean of
    ``supersample`` x ``supersample`` rays over its square (1: one ray at its centre)."""
    corner = np.array([SIDE_PLANE_X, SIDE_Y0, SIDE_TOP])
    return _upright_view(corner, np.array([0.0, 1.0, 0.0]), np.array([1.0, 0.0, 0.0]), supersample)


def cross_view(supersample: int = SIDE_SUPERSAMPLE) -> AreaSampledView:
    """The 72x72 cross view (the side view turned a right angle; see the module docstring)."""
    corner = np.array([CROSS_X0, CROSS_PLANE_Y, SIDE_TOP])
    return _upright_view(corner, np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), supersample)


def _upright_view(
    corner: np.ndarray, across: np.ndarray, direction: np.ndarray, supersample: int
) -> AreaSampledView:
    """A 72x72 view of ``SIDE_RES`` pixels from the plane through ``corner`` (its top-left
    corner) looking along ``direction``: rows down from ``SIDE_TOP``, columns along ``across``,
    ``supersample`` x ``supersample`` rays a pixel."""
    checked_supersample(supersample)
    step = SIDE_RES / supersample
    fine = OrthoView(
        origin0=corner + across * (step / 2) - np.array([0.0, 0.0, step / 2]),
        axis_a=np.array([0.0, 0.0, -1.0]),
        axis_b=across,
        step_a=step,
        step_b=step,
        shape=(SIDE_SIZE * supersample, SIDE_SIZE * supersample),
        direction=direction,
        far=SIDE_FAR,
        static=[platform_solid()],
    )
    return AreaSampledView(fine, supersample)


def heights(view: OrthoView, solids: Iterable[Solid]) -> np.ndarray:
    """Top-down heightmap in metres (float32) from the heightmap view."""
    return (HEIGHTMAP_CAMERA_Z - view.render(solids)).astype(np.float32)
