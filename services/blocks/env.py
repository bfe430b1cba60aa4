"""The block-construction environment: spatial pick/place actions on a PyBullet scene.

Pixel convention (``geometry``): action (px, py) is the point x = 0.35 + px*RES,
y = -0.15 + py*RES, RES = 0.3/90, and ``heightmap[px, py]`` is the height there.

The arm is not simulated; a step models what matters for learning:

- Pick (hand empty): the gripper point is (x, y, window max - 0.01 m), the window
  being pixels px-4..px+4, py-4..py+4 of the heightmap. The nearest block (3-D
  distance of its centre) within 5 cm in xy and 2.5 cm in z of that point is taken,
  provided the fingers overlap its side: the gripper height lies between 5 mm above
  the block's lowest point and its highest point. A pick that finds nothing is a
  wasted step. The held block leaves the scene (parked outside it) and keeps its xy
  offset from the gripper point and its orientation. Bodies that rested on it or
  leaned over it are woken and simulated until at rest.
- In-hand image: the 24x24 heightmap crop around the pick pixel (pick pixel at index
  [12, 12], ground outside the image) taken just before the pick, relative to the
  pick surface: ``clip(crop - (window max - 0.03), 0, 0.03)``, so the top 3 cm of
  the picked surface reads 0..0.03 m whatever the height of the stack. Zeros while
  the hand is empty.
- Place (holding): the block returns at (x, y) plus its offset, with its orientation,
  its lowest point 1 cm above the support: the highest heightmap value in the window
  or under its footprint (dilated by one pixel), so it never starts inside another
  body (the grasp's height offset is not kept: with no arm descending until contact
  it would start the block inside what is below). Then physics runs until every body
  is at rest (checked every 10 steps after ``config.settle_steps``) or
  ``config.max_settle_steps``, after which anything still moving is stopped where
  it is; an imprecise place tips, slides or knocks over blocks, and unstable
  structures fall.
- A block (not the held one) whose centre leaves the workspace rectangle is reported
  by ``left_workspace``; the episode loop ends the episode there.

Masses, friction, gravity and rate follow docs/reference.md. The scene is created in the
constructor: build the environment in the process that uses it.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass

import numpy as np

from common.config import EnvConfig
from common.episode import IN_HAND_MAX_M, IN_HAND_SIZE, Observation
from common.goal_graph import AbstractState, GoalGraph
from services.blocks import geometry as g
from services.blocks.abstraction import Reading, read_structure
from services.blocks.heightmap import (
    HEIGHTMAP_CAMERA_Z,
    SIDE_SUPERSAMPLE,
    AreaSampledView,
    Patch,
    cross_view,
    heightmap_view,
    side_view,
    solid,
)
from services.blocks.layout import spawn_layout
from services.blocks.scene import Scene

PICK_XY_TOL = 0.05
PICK_Z_TOL = 0.025
FINGER_OVERLAP = 0.005
WAKE_MARGIN = 0.002
_CROP_HALF = IN_HAND_SIZE // 2


@dataclass(frozen=True)
class HeldBlock:
    """The block in the hand: its kind and the xy offset of its centre from the gripper point."""

    kind: str
    offset: np.ndarray


@dataclass
class _Held:
    index: int
    offset: np.ndarray
    quaternion: tuple[float, float, float, float]
    relative: np.ndarray  # vertices minus centre, world orientation


def _check_pixel(name: str, value: object) -> int:
    try:
        v = operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(
            f"{name} must be an integer pixel in 0..{g.IMAGE_SIZE - 1}, got {value!r}"
        ) from None
    if not 0 <= v < g.IMAGE_SIZE:
        raise ValueError(f"{name} must be an integer pixel in 0..{g.IMAGE_SIZE - 1}, got {v}")
    return v


def _window_max(hm: np.ndarray, px: int, py: int) -> float:
    w = g.WINDOW_HALF_PX
    return float(hm[max(px - w, 0) : px + w + 1, max(py - w, 0) : py + w + 1].max())


def _pixel_span(lo: float, hi: float, origin: float) -> tuple[int, int]:
    """Pixels whose points lie in [lo, hi], dilated by one pixel, clipped to the image."""
    i0 = int(np.ceil((lo - origin) / g.RES)) - 1
    i1 = int(np.floor((hi - origin) / g.RES)) + 1
    return max(i0, 0), min(i1, g.IMAGE_SIZE - 1)


class BlockEnv:
    """The block domain for one goal at a time (see the module docstring).

    ``scene`` is the PyBullet scene; ``physics_steps`` counts simulation steps so far and
    ``resets`` the episodes begun.
    ``reset_yaw_noise`` > 0 turns each spawned block by a yaw drawn uniformly from
    +-``reset_yaw_noise`` rad (the paper's orientation noise on resets; off by default).
    """

    def __init__(
        self,
        graph: GoalGraph,
        seed: int = 0,
        config: EnvConfig | None = None,
        reset_yaw_noise: float = 0.0,
    ) -> None:
        if reset_yaw_noise < 0:
            raise ValueError(f"reset_yaw_noise must be >= 0 rad, got {reset_yaw_noise}")
        self.graph = graph
        self.reset_yaw_noise = reset_yaw_noise
        self.config = config if config is not None else EnvConfig()
        c = self.config
        if c.settle_steps < 0 or c.max_settle_steps < 1:
            raise ValueError(
                f"env.settle_steps must be >= 0 and env.max_settle_steps >= 1,"
                f" got {c.settle_steps} and {c.max_settle_steps}"
            )
        if c.spawn_min_gap_m < 0:
            raise ValueError(f"env.spawn_min_gap_m must be >= 0, got {c.spawn_min_gap_m}")
        self._rng = np.random.default_rng(seed)
        self.scene = Scene(c.sim_hz)
        self._top = heightmap_view()
        self._upright: dict[tuple[str, int], AreaSampledView] = {}  # side/cross views
        self._bodies: list[int] = []
        self._kinds: list[str] = []
        self._held: _Held | None = None
        self._in_hand = np.zeros((IN_HAND_SIZE, IN_HAND_SIZE), dtype=np.float32)
        self._goal: int | None = None
        self._patches: dict[int, tuple[tuple, Patch | None]] = {}
        self._poses: list[tuple[int, g.BlockPose, tuple]] | None = None
        self._heightmap: np.ndarray | None = None
        self._reading: Reading | None = None
        self.physics_steps = 0
        self.resets = 0

    # -- episode --------------------------------------------------------------------------------
    def reset(self, goal: int) -> Observation:
        """Spawn the blocks ``goal`` needs off the platform (seeded) with an empty platform."""
        if not isinstance(goal, int | np.integer) or not 0 <= goal < len(self.graph):
            raise ValueError(
                f"goal must be a structure index in 0..{len(self.graph) - 1}, got {goal!r}"
            )
        self._goal = int(goal)
        self.resets += 1
        self._kinds = self.graph.block_kinds(self._goal)
        centres = spawn_layout(self._kinds, self._rng, self.config.spawn_min_gap_m)
        self._bodies = self.scene.acquire(self._kinds)
        yaws = np.zeros(len(self._kinds))
        if self.reset_yaw_noise > 0:
            yaws = self._rng.uniform(-self.reset_yaw_noise, self.reset_yaw_noise, len(yaws))
        for body, kind, (x, y), yaw in zip(self._bodies, self._kinds, centres, yaws, strict=True):
            turn = (0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2)))
            self.scene.place(body, (x, y, g.shape(kind).half_height), turn)
        self.scene.sleep(self._bodies)
        self._held = None
        self._in_hand = np.zeros_like(self._in_hand)
        self._invalidate()
        return self._observation()

    def step(self, px: int, py: int) -> Observation:
        """Pick at pixel (px, py) if the hand is empty, else place there."""
        px, py = _check_pixel("px", px), _check_pixel("py", py)
        if self._goal is None:
            raise RuntimeError("step() before reset(): call reset(goal) first")
        if self._held is None:
            self._pick(px, py)
        else:
            self._place(px, py, self._held)
        return self._observation()

    @property
    def holding(self) -> bool:
        """True while a block is in the hand."""
        return self._held is not None

    @property
    def held(self) -> HeldBlock | None:
        """The held block's kind and offset from the gripper, or None."""
        if self._held is None:
            return None
        return HeldBlock(self._kinds[self._held.index], self._held.offset.copy())

    @property
    def goal(self) -> int | None:
        """The goal of the current episode (None before the first reset)."""
        return self._goal

    def push(self, block: int, velocity: tuple[float, float, float]) -> None:
        """Knock block ``block`` (an index into ``poses()``) with a linear velocity in m/s and
        simulate until everything is at rest: a disturbance for tests and studies."""
        active = self._active()
        if not 0 <= block < len(active):
            raise ValueError(f"block must index poses() in 0..{len(active) - 1}, got {block}")
        self.scene.push(self._bodies[active[block][0]], velocity)
        self._settle()

    # -- reading the state ----------------------------------------------------------------------
    def poses(self) -> list[g.BlockPose]:
        """True poses of the blocks in the scene (the held block excluded)."""
        return [pose for _, pose, _ in self._active()]

    def reading(self) -> Reading:
        """The abstraction with the reason for a set flag."""
        if self._reading is None:
            self._reading = read_structure(self.graph, self.poses())
        return self._reading

    def abstract_state(self) -> AbstractState:
        """Abstraction of the current true poses (held block excluded)."""
        return self.reading().state

    def left_workspace(self) -> bool:
        """True when a block (not the held one) has its centre outside the workspace."""
        return any(not g.in_workspace(*pose.position[:2]) for pose in self.poses())

    def progress(self, goal: int) -> float:
        """Fraction of ``goal``'s blocks correctly placed: the blocks of the clean layers
        from the bottom that match the goal (see ``abstraction``)."""
        if not 0 <= goal < len(self.graph):
            raise ValueError(
                f"goal must be a structure index in 0..{len(self.graph) - 1}, got {goal!r}"
            )
        correct = self.graph.correct_blocks(self.abstract_state().structure, goal)
        return correct / max(1, self.graph.num_blocks(goal))

    def heightmap(self) -> np.ndarray:
        """The current 90x90 heightmap in metres (a copy)."""
        return self._current_heightmap().copy()

    def side_view(self, supersample: int = SIDE_SUPERSAMPLE) -> np.ndarray:
        """72x72 float32 depth of the platform from the side, each pixel the mean of
        ``supersample`` squared rays (see ``heightmap.side_view``)."""
        return self._render_upright("side", supersample)

    def cross_view(self, supersample: int = SIDE_SUPERSAMPLE) -> np.ndarray:
        """72x72 float32 depth of the platform from its near end, the side view turned a right
        angle (see ``heightmap.cross_view``)."""
        return self._render_upright("cross", supersample)

    def side_views(self, supersample: int, cross: bool) -> np.ndarray:
        """The side view (72, 72), or with ``cross`` the side and cross views stacked
        (2, 72, 72): what a side-view classifier reads."""
        side = self.side_view(supersample)
        return np.stack((side, self.cross_view(supersample))) if cross else side

    def _render_upright(self, name: str, supersample: int) -> np.ndarray:
        key = (name, supersample)
        if key not in self._upright:
            self._upright[key] = (side_view if name == "side" else cross_view)(supersample)
        solids = [solid(p.kind, p.position, p.rotation) for p in self.poses()]
        return self._upright[key].render(solids).astype(np.float32)

    def render_rgb(self, width: int = 480, height: int = 360) -> np.ndarray:
        """An RGB picture (height, width, 3) uint8 of the scene, for people."""
        return self.scene.render_rgb(width, height)

    def close(self) -> None:
        """Release the physics client."""
        self.scene.close()

    def __enter__(self) -> BlockEnv:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- actions --------------------------------------------------------------------------------
    def _pick(self, px: int, py: int) -> None:
        hm = self._current_heightmap()
        x, y = g.pixel_to_world(px, py)
        top = _window_max(hm, px, py)
        grip_z = top - g.GRIPPER_PICK_DEPTH
        best: tuple[float, int, g.BlockPose] | None = None
        for index, pose, _ in self._active():
            c = pose.position
            dxy = float(np.hypot(c[0] - x, c[1] - y))
            if dxy > PICK_XY_TOL or abs(c[2] - grip_z) > PICK_Z_TOL:
                continue
            lo, hi = pose.bounds
            if not lo[2] + FINGER_OVERLAP <= grip_z <= hi[2]:
                continue
            dist = float(np.hypot(dxy, c[2] - grip_z))
            if best is None or dist < best[0]:
                best = (dist, index, pose)
        if best is None:
            return
        _, index, pose = best
        padded = np.pad(hm, _CROP_HALF)
        crop = padded[px : px + IN_HAND_SIZE, py : py + IN_HAND_SIZE]
        self._in_hand = np.clip(crop - (top - IN_HAND_MAX_M), 0.0, IN_HAND_MAX_M).astype(np.float32)
        body = self._bodies[index]
        _, quat = self.scene.pose(body)
        relative = pose.vertices - pose.position
        self._held = _Held(index, pose.position[:2] - np.array([x, y]), tuple(quat), relative)
        disturbed = self._resting_on(pose, index)
        self.scene.park(body)
        self._invalidate()
        if disturbed:
            self.scene.wake(disturbed)
            self._settle()

    def _resting_on(self, picked: g.BlockPose, picked_index: int) -> list[int]:
        """Bodies whose footprint overlaps the picked block's and that are not wholly below it."""
        lo, hi = picked.bounds
        out: list[int] = []
        for index, pose, _ in self._active():
            if index == picked_index:
                continue
            other_lo, other_hi = pose.bounds
            apart = (other_hi[:2] < lo[:2] - WAKE_MARGIN) | (other_lo[:2] > hi[:2] + WAKE_MARGIN)
            if not apart.any() and other_hi[2] > lo[2] + WAKE_MARGIN:
                out.append(self._bodies[index])
        return out

    def _place(self, px: int, py: int, held: _Held) -> None:
        hm = self._current_heightmap()
        x, y = g.pixel_to_world(px, py)
        cx, cy = x + held.offset[0], y + held.offset[1]
        rel = held.relative
        ix = _pixel_span(cx + rel[:, 0].min(), cx + rel[:, 0].max(), g.WORKSPACE_X[0])
        iy = _pixel_span(cy + rel[:, 1].min(), cy + rel[:, 1].max(), g.WORKSPACE_Y[0])
        support = _window_max(hm, px, py)
        if ix[0] <= ix[1] and iy[0] <= iy[1]:
            support = max(support, float(hm[ix[0] : ix[1] + 1, iy[0] : iy[1] + 1].max()))
        cz = support + g.PLACE_CLEARANCE - rel[:, 2].min()
        self.scene.place(self._bodies[held.index], (cx, cy, cz), held.quaternion)
        self._held = None
        self._in_hand = np.zeros_like(self._in_hand)
        self._settle()

    def _settle(self) -> None:
        bodies = [self._bodies[i] for i in range(len(self._bodies)) if self._is_active(i)]
        self.physics_steps += self.scene.settle(
            bodies, self.config.settle_steps, self.config.max_settle_steps
        )
        self._invalidate()

    # -- caches ---------------------------------------------------------------------------------
    def _is_active(self, index: int) -> bool:
        return self._held is None or index != self._held.index

    def _invalidate(self) -> None:
        self._poses = None
        self._heightmap = None
        self._reading = None

    def _active(self) -> list[tuple[int, g.BlockPose, tuple]]:
        """(index, pose, raw pose key) of every block in the scene."""
        if self._poses is None:
            out = []
            for index, body in enumerate(self._bodies):
                if not self._is_active(index):
                    continue
                pos, quat = self.scene.pose(body)
                pose = g.BlockPose(self._kinds[index], np.array(pos), g.quat_to_matrix(quat))
                out.append((index, pose, (pos, quat)))
            self._poses = out
        return self._poses

    def _current_heightmap(self) -> np.ndarray:
        if self._heightmap is None:
            patches = []
            for index, pose, key in self._active():
                body = self._bodies[index]
                cached = self._patches.get(body)
                if cached is None or cached[0] != key:
                    cached = (key, self._top.patch(solid(pose.kind, pose.position, pose.rotation)))
                    self._patches[body] = cached
                patches.append(cached[1])
            depth = self._top.compose(patches)
            self._heightmap = (HEIGHTMAP_CAMERA_Z - depth).astype(np.float32)
        return self._heightmap

    def _observation(self) -> Observation:
        return Observation(
            heightmap=self._current_heightmap().copy(),
            in_hand=self._in_hand.copy(),
            holding=self._held is not None,
        )
