"""Geometry of the block domain (docs/reference.md): workspace, pixel grid, platform, block shapes.

Frames and conventions, used by every module of the domain:

- World frame: x away from the robot, y to its left, z up, metres. The workspace is
  x in [0.35, 0.65], y in [-0.15, 0.15]; the ground is z = 0.
- Pixels: pixel (px, py) is the point x = 0.35 + px * RES, y = -0.15 + py * RES with
  RES = 0.3 / 90, for px, py in 0..89. Images are indexed ``image[px, py]``, i.e. the
  first axis is x and the second is y (the Q-map uses the same indexing).
- The platform's long axis is y. "Left" is the side of smaller y: a cube is a left
  cube (``c__``) when its y is below the platform's centre y = -0.075, a right cube
  (``__c``) when above it. The oracle and the abstraction share this rule.
- A block's pose is the pose of its body frame, whose origin is the centre of the
  block's bounding box (for roofs the body origin is not the centre of mass of the
  triangle; inertia is set about that origin, which makes a roof slightly less stable
  than a uniform prism, harmless at these sizes).

Block sizes (x, y, z): cube 0.03 m; brick 0.03 x 0.09 x 0.03 (long axis along y); roof
a triangular prism 0.03 x 0.084 x 0.029 with its ridge along y. The novel objects take
a cube's place (``t__``, ``t_t``, ``y__``, ``y_y`` sit where ``c__``, ``c_c`` do): the
small roof is the roof's prism cut to a cube's 0.03 m length (0.03 x 0.03 x 0.029,
ridge along y), the cylinder 0.03 across and 0.03 high, standing on an end.

Every block kind is a convex solid described by its vertices and its faces as
half-spaces ``n . p <= d`` in the body frame; the heightmap, footprint and
abstraction work from these, so they need no physics engine. The cylinder's faces
are a circumscribed 24-gon (at most 0.13 mm outside the true surface); the physics
uses a true cylinder.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from common.episode import BLOCK_SIZE_M, HEIGHTMAP_SIZE, PLATFORM_TOP_M

# -- workspace and pixels ------------------------------------------------------------------------
WORKSPACE_X = (0.35, 0.65)
WORKSPACE_Y = (-0.15, 0.15)
IMAGE_SIZE = HEIGHTMAP_SIZE
RES = 0.3 / IMAGE_SIZE
WINDOW_HALF_PX = 4  # the +-4.5 px window: pixels px-4..px+4
GRIPPER_PICK_DEPTH = 0.01  # pick: gripper at window max - 0.01 m
PLACE_CLEARANCE = 0.01  # place: lowest point of the held block at support + 0.01 m

# -- platform ------------------------------------------------------------------------------------
PLATFORM_CENTER = (0.595, -0.075)
PLATFORM_HALF = (0.04, 0.06, PLATFORM_TOP_M / 2)
PLATFORM_TOP = 2 * PLATFORM_HALF[2]
PLATFORM_X = (PLATFORM_CENTER[0] - PLATFORM_HALF[0], PLATFORM_CENTER[0] + PLATFORM_HALF[0])
PLATFORM_Y = (PLATFORM_CENTER[1] - PLATFORM_HALF[1], PLATFORM_CENTER[1] + PLATFORM_HALF[1])

# -- layers --------------------------------------------------------------------------------------
LAYER_HEIGHT = BLOCK_SIZE_M
CUBE_SIDE_OFFSET = 0.0225  # a left/right cube's target offset from the centre line along y

# -- physics constants ---------------------------------------------------------------------------
BLOCK_MASS = 0.1
LATERAL_FRICTION = 1.0
GRAVITY = -10.0

KINDS = ("cube", "brick", "roof", "small_roof", "cylinder")


@dataclass(frozen=True)
class Shape:
    """A block kind as a convex solid in its body frame.

    ``size`` is the bounding box (x, y, z) in metres, ``vertices`` (V, 3) the corners
    (points on the circles for the cylinder), ``normals`` (F, 3) and ``offsets`` (F,)
    the faces as half-spaces ``normals @ p <= offsets``.
    """

    kind: str
    size: tuple[float, float, float]
    vertices: np.ndarray
    normals: np.ndarray
    offsets: np.ndarray

    @property
    def half_height(self) -> float:
        """Distance from the body origin down to the lowest point when upright."""
        return self.size[2] / 2


def _box(kind: str, size: tuple[float, float, float]) -> Shape:
    half = np.array(size) / 2
    signs = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    normals = np.vstack([np.eye(3), -np.eye(3)])
    offsets = np.concatenate([half, half])
    return Shape(kind, size, signs * half, normals, offsets)


def prism_profile(width: float, height: float, inset: float = 0.0) -> np.ndarray:
    """The roof's triangular cross-section (3, 2) in (x, z), bottom corners then apex,
    optionally moved inward by ``inset`` on every side (scaled about the incentre)."""
    tri = np.array([[-width / 2, -height / 2], [width / 2, -height / 2], [0.0, height / 2]])
    if inset == 0.0:
        return tri
    side = np.hypot(width / 2, height)
    perimeter = width + 2 * side
    incentre = (width * tri[2] + side * tri[0] + side * tri[1]) / perimeter
    inradius = width * height / perimeter
    return incentre + (tri - incentre) * (inradius - inset) / inradius


def _prism(kind: str, size: tuple[float, float, float]) -> Shape:
    width, length, height = size
    tri = prism_profile(width, height)
    vertices = np.array([[x, sy * length / 2, z] for sy in (-1, 1) for x, z in tri])
    slope = np.array([height, 0.0, width / 2]) / np.hypot(height, width / 2)
    normals = np.array(
        [[0, 0, -1], [0, 1, 0], [0, -1, 0], slope, slope * np.array([-1, 1, 1])], dtype=float
    )
    slant = slope[0] * width / 2 - slope[2] * height / 2
    offsets = np.array([height / 2, length / 2, length / 2, slant, slant])
    return Shape(kind, size, vertices, normals, offsets)


def _cylinder(kind: str, radius: float, height: float, sides: int = 24) -> Shape:
    angles = 2 * np.pi * np.arange(sides) / sides
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    vertices = np.array(
        [[radius * c, radius * s, z] for z in (-height / 2, height / 2) for c, s in ring]
    )
    normals = np.vstack([np.column_stack([ring, np.zeros(sides)]), [[0, 0, 1], [0, 0, -1]]])
    offsets = np.concatenate([np.full(sides, radius), [height / 2, height / 2]])
    return Shape(kind, (2 * radius, 2 * radius, height), vertices, normals, offsets)


SHAPES: dict[str, Shape] = {
    "cube": _box("cube", (0.03, 0.03, 0.03)),
    "brick": _box("brick", (0.03, 0.09, 0.03)),
    "roof": _prism("roof", (0.03, 0.084, 0.029)),
    "small_roof": _prism("small_roof", (0.03, 0.03, 0.029)),
    "cylinder": _cylinder("cylinder", 0.015, 0.03),
}


def shape(kind: str) -> Shape:
    """The shape of a block kind; raises ValueError naming an unknown kind."""
    try:
        return SHAPES[kind]
    except KeyError:
        raise ValueError(f"unknown block kind {kind!r} (known: {', '.join(KINDS)})") from None


# -- poses ---------------------------------------------------------------------------------------
def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (x, y, z, w); columns are the body axes."""
    x, y, z, w = np.asarray(quat, dtype=float)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def world_vertices(kind: str, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """The block's vertices (V, 3) in the world frame."""
    return shape(kind).vertices @ np.asarray(rotation).T + np.asarray(position)


# -- pixels --------------------------------------------------------------------------------------
def pixel_to_world(px: int, py: int) -> tuple[float, float]:
    """World (x, y) of pixel (px, py)."""
    return WORKSPACE_X[0] + px * RES, WORKSPACE_Y[0] + py * RES


def world_to_pixel(x: float, y: float) -> tuple[int, int]:
    """The pixel nearest to world (x, y), clipped to the image."""
    px = int(np.clip(round((x - WORKSPACE_X[0]) / RES), 0, IMAGE_SIZE - 1))
    py = int(np.clip(round((y - WORKSPACE_Y[0]) / RES), 0, IMAGE_SIZE - 1))
    return px, py


def in_workspace(x: float, y: float) -> bool:
    """True when (x, y) lies inside the workspace rectangle."""
    return WORKSPACE_X[0] <= x <= WORKSPACE_X[1] and WORKSPACE_Y[0] <= y <= WORKSPACE_Y[1]


def layer_of(z: float) -> int:
    """Layer index of a block whose centre is at height z (docs/reference.md)."""
    return int(round((z - LAYER_HEIGHT / 2 - PLATFORM_TOP) / LAYER_HEIGHT))


@dataclass(frozen=True)
class BlockPose:
    """A block's kind and true pose: centre position (3,) and rotation matrix (3, 3)."""

    kind: str
    position: np.ndarray
    rotation: np.ndarray

    @cached_property
    def vertices(self) -> np.ndarray:
        """The block's vertices (V, 3) in the world frame."""
        return world_vertices(self.kind, self.position, self.rotation)

    @cached_property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box of the block: (min corner, max corner), each (3,)."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


def euler_matrix(roll: float = 0.0, pitch: float = 0.0, yaw: float = 0.0) -> np.ndarray:
    """Rotation matrix R = Rz(yaw) @ Ry(pitch) @ Rx(roll)."""
    cr, sr, cp, sp, cy, sy = (
        np.cos(roll),
        np.sin(roll),
        np.cos(pitch),
        np.sin(pitch),
        np.cos(yaw),
        np.sin(yaw),
    )
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def block_pose(
    kind: str,
    x: float,
    y: float,
    z: float | None = None,
    yaw: float = 0.0,
    roll: float = 0.0,
    pitch: float = 0.0,
) -> BlockPose:
    """A pose from coordinates and Euler angles; ``z`` defaults to resting on the ground."""
    zc = shape(kind).half_height if z is None else z
    return BlockPose(kind, np.array([x, y, zc], dtype=float), euler_matrix(roll, pitch, yaw))
