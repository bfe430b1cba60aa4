"""The PyBullet scene: one DIRECT client, the ground and platform, and a pool of block bodies.

Design decisions:

- One DIRECT client per ``Scene``; create it in the process that uses it (after any
  fork). Several scenes may live in one process (each has its own client id).
- pybullet prints its build banner from C when imported; the import runs with file
  descriptors 1 and 2 pointed at /dev/null (and C stdio flushed) so that ``--json``
  output stays one JSON document.
- One collision shape and one visual shape per block kind, created on first use and
  shared by every body of that kind. Boxes and cylinders use Bullet primitives; roofs
  are convex hulls shrunk by Bullet's 1 mm hull margin so that their contact surface
  is the nominal prism (otherwise a roof rests 1 mm high).
- Bodies are pooled per kind and never removed: a reset re-places the bodies it
  needs and parks the rest. A parked body is static (mass 0) at its own slot far
  outside the workspace and every camera, so it costs nothing in a physics step. The
  held block is parked the same way. Memory therefore stops growing once the pool
  holds the largest goal's blocks.
- Blocks use Bullet's friction anchors: without them a stack of boxes creeps and
  tilts a little at every disturbance (a five-layer tower leans over after a few
  places with the default 50 solver iterations); with them it stays within a few
  milliradians at no extra cost.
- Resting bodies are put to sleep; a step of the simulation then only integrates the
  bodies disturbed by a place (Bullet wakes a sleeping body when an awake one touches
  it), which is most of the speed of this domain.
"""

from __future__ import annotations

import ctypes
import os
import sys
from collections.abc import Sequence
from types import ModuleType

import numpy as np

from services.blocks import geometry as g


def _import_pybullet() -> ModuleType:
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        import pybullet

        ctypes.CDLL(None).fflush(None)
    finally:
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)
    return pybullet


p = _import_pybullet()

COLORS: dict[str, tuple[float, float, float, float]] = {
    "cube": (0.85, 0.25, 0.2, 1.0),
    "brick": (0.2, 0.45, 0.85, 1.0),
    "roof": (0.2, 0.7, 0.3, 1.0),
    "small_roof": (0.6, 0.3, 0.8, 1.0),
    "cylinder": (0.95, 0.8, 0.2, 1.0),
}
HULL_MARGIN = 0.001
PARK_X = 20.0
PARK_SPACING = 0.5
LINEAR_REST = 2e-3  # m/s: a body slower than this (and ANGULAR_REST) is at rest
ANGULAR_REST = 2e-2  # rad/s
REST_CHECK_EVERY = 10  # physics steps between rest checks


class Scene:
    """A PyBullet world with the ground, the static platform and pooled block bodies."""

    def __init__(self, sim_hz: int = 240) -> None:
        if sim_hz <= 0:
            raise ValueError(f"sim_hz must be positive, got {sim_hz}")
        self.client = p.connect(p.DIRECT)
        self._kw = {"physicsClientId": self.client}
        p.setGravity(0, 0, g.GRAVITY, **self._kw)
        p.setTimeStep(1.0 / sim_hz, **self._kw)
        self._shapes: dict[str, tuple[int, int]] = {}
        self._pool: dict[str, list[int]] = {}
        self._slot: dict[int, int] = {}
        self._build_static()

    def _build_static(self) -> None:
        ground = p.createCollisionShape(p.GEOM_PLANE, **self._kw)
        ground_visual = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[0.6, 0.6, 0.0005], rgbaColor=[0.9, 0.9, 0.88, 1], **self._kw
        )
        floor = p.createMultiBody(0, ground, ground_visual, basePosition=[0.5, 0, 0], **self._kw)
        p.changeDynamics(floor, -1, lateralFriction=g.LATERAL_FRICTION, **self._kw)
        half = list(g.PLATFORM_HALF)
        platform = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, **self._kw)
        platform_visual = p.createVisualShape(
            p.GEOM_BOX, halfExtents=half, rgbaColor=[0.45, 0.4, 0.35, 1], **self._kw
        )
        self.platform = p.createMultiBody(
            0,
            platform,
            platform_visual,
            basePosition=[*g.PLATFORM_CENTER, g.PLATFORM_HALF[2]],
            **self._kw,
        )
        p.changeDynamics(self.platform, -1, lateralFriction=g.LATERAL_FRICTION, **self._kw)

    # -- shapes and bodies ----------------------------------------------------------------------
    def _shape(self, kind: str) -> tuple[int, int]:
        if kind not in self._shapes:
            s = g.shape(kind)
            color = list(COLORS[kind])
            if kind == "cylinder":
                radius, height = s.size[0] / 2, s.size[2]
                col = p.createCollisionShape(
                    p.GEOM_CYLINDER, radius=radius, height=height, **self._kw
                )
                vis = p.createVisualShape(
                    p.GEOM_CYLINDER, radius=radius, length=height, rgbaColor=color, **self._kw
                )
            elif kind in ("roof", "small_roof"):
                col = p.createCollisionShape(
                    p.GEOM_MESH, vertices=_prism_vertices(s, HULL_MARGIN).tolist(), **self._kw
                )
                vis = p.createVisualShape(
                    p.GEOM_MESH,
                    vertices=s.vertices.tolist(),
                    indices=_PRISM_TRIANGLES,
                    rgbaColor=color,
                    **self._kw,
                )
            else:
                half = [d / 2 for d in s.size]
                col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, **self._kw)
                vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=color, **self._kw)
            self._shapes[kind] = (col, vis)
        return self._shapes[kind]

    def _new_body(self, kind: str) -> int:
        col, vis = self._shape(kind)
        slot = len(self._slot)
        body = p.createMultiBody(
            g.BLOCK_MASS,  # created dynamic: a body created static cannot become dynamic later
            col,
            vis,
            basePosition=[PARK_X + PARK_SPACING * slot, 0.0, 1.0],
            useMaximalCoordinates=True,
            **self._kw,
        )
        p.changeDynamics(body, -1, lateralFriction=g.LATERAL_FRICTION, frictionAnchor=1, **self._kw)
        self._slot[body] = slot
        return body

    def acquire(self, kinds: Sequence[str]) -> list[int]:
        """One parked body per entry of ``kinds``, reusing the pool and parking every other
        pooled body; returns the bodies in the order of ``kinds``."""
        need: dict[str, int] = {}
        out: list[int] = []
        for kind in kinds:
            pool = self._pool.setdefault(kind, [])
            used = need.get(kind, 0)
            if used == len(pool):
                pool.append(self._new_body(kind))
            out.append(pool[used])
            need[kind] = used + 1
        for kind, pool in self._pool.items():
            for body in pool[need.get(kind, 0) :]:
                self.park(body)
        for body in out:
            self.park(body)
        return out

    def park(self, body: int) -> None:
        """Make ``body`` static and move it to its parking slot outside the workspace."""
        p.changeDynamics(body, -1, mass=0.0, **self._kw)
        p.resetBasePositionAndOrientation(
            body, [PARK_X + PARK_SPACING * self._slot[body], 0.0, 1.0], [0, 0, 0, 1], **self._kw
        )

    def place(self, body: int, position: Sequence[float], quaternion: Sequence[float]) -> None:
        """Make ``body`` dynamic at a pose, at rest and awake."""
        p.changeDynamics(body, -1, mass=g.BLOCK_MASS, **self._kw)
        p.resetBasePositionAndOrientation(body, list(position), list(quaternion), **self._kw)
        p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], **self._kw)
        p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, **self._kw)

    def pose(
        self, body: int
    ) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
        """Position and quaternion (x, y, z, w) of a body."""
        return p.getBasePositionAndOrientation(body, **self._kw)

    def push(self, body: int, linear: Sequence[float]) -> None:
        """Give a body a linear velocity and wake it."""
        p.resetBaseVelocity(body, list(linear), [0, 0, 0], **self._kw)
        p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, **self._kw)

    def wake(self, bodies: Sequence[int]) -> None:
        """Wake bodies so the next physics steps integrate them."""
        for body in bodies:
            p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_WAKE_UP, **self._kw)

    def sleep(self, bodies: Sequence[int]) -> None:
        """Stop and put bodies to sleep (until something awake touches them)."""
        for body in bodies:
            p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], **self._kw)
            p.changeDynamics(body, -1, activationState=p.ACTIVATION_STATE_SLEEP, **self._kw)

    # -- physics --------------------------------------------------------------------------------
    def at_rest(self, bodies: Sequence[int]) -> bool:
        """True when every body moves slower than the rest thresholds."""
        for body in bodies:
            lin, ang = p.getBaseVelocity(body, **self._kw)
            if np.dot(lin, lin) > LINEAR_REST**2 or np.dot(ang, ang) > ANGULAR_REST**2:
                return False
        return True

    def settle(self, bodies: Sequence[int], min_steps: int, max_steps: int) -> int:
        """Step until ``bodies`` are at rest (checked every few steps after ``min_steps``)
        or ``max_steps`` have run, then put them to sleep; returns the steps taken.

        Bodies still moving at the bound are stopped where they are."""
        steps = 0
        chunk = max(1, min(min_steps, max_steps))
        while steps < max_steps:
            for _ in range(min(chunk, max_steps - steps)):
                p.stepSimulation(**self._kw)
            steps += min(chunk, max_steps - steps)
            if self.at_rest(bodies):
                break
            chunk = REST_CHECK_EVERY
        self.sleep(bodies)
        return steps

    # -- rendering ------------------------------------------------------------------------------
    def render_rgb(self, width: int, height: int) -> np.ndarray:
        """An RGB image (height, width, 3) uint8 of the platform and workspace, for people."""
        if width <= 0 or height <= 0:
            raise ValueError(f"image size must be positive, got {width}x{height}")
        target = [g.PLATFORM_CENTER[0], g.PLATFORM_CENTER[1], 0.07]
        view = p.computeViewMatrixFromYawPitchRoll(
            target, distance=0.42, yaw=-55, pitch=-22, roll=0, upAxisIndex=2, **self._kw
        )
        proj = p.computeProjectionMatrixFOV(
            fov=45, aspect=width / height, nearVal=0.01, farVal=2.0, **self._kw
        )
        _, _, rgba, _, _ = p.getCameraImage(
            width, height, view, proj, renderer=p.ER_TINY_RENDERER, **self._kw
        )
        return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[:, :, :3].copy()

    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        if self.client >= 0:
            p.disconnect(**self._kw)
            self.client = -1


_PRISM_TRIANGLES = [0, 2, 1, 3, 4, 5, 0, 1, 4, 0, 4, 3, 1, 2, 5, 1, 5, 4, 2, 0, 3, 2, 3, 5]


def _prism_vertices(s: g.Shape, inset: float) -> np.ndarray:
    """The prism's six vertices moved inward by ``inset`` on every face."""
    width, length, height = s.size
    tri = g.prism_profile(width, height, inset)
    half = length / 2 - inset
    return np.array([[x, sy * half, z] for sy in (-1, 1) for x, z in tri])
