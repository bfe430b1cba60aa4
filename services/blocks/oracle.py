"""A scripted oracle that builds a goal from true poses through the policy's action interface.

The oracle places the goal's blocks bottom up, left block of a pair before right (the
graph's canonical path). "Cube" below means any paired kind: cube, cylinder or small
roof, which take the same places. For each block it picks a free block of the needed
kind (one not touching the platform, nearest to the platform centre) at the pixel
nearest to its centre, then places it so that its centre lands on the target: the
platform centre line at x = 0.595 for the bottom layer (centre y for a brick or roof,
centre y -+ 0.0225 m for a left/right cube), and on the blocks actually below for
upper layers (the midpoint of two cubes or a brick's centre for a centred block; the
cube below, or the brick's centre -+ 0.0225 m, for a cube). The place pixel is the one
nearest to target - held offset (the env reports the offset).

After every step it compares the abstraction with its intent (the structure it has
built so far, unflagged) and counts disagreements. After a disagreement it carries
on from the state it reads if that is an unflagged structure on its path, and gives
up otherwise (it does not clear clutter).

``services.actor.oracle_policy`` runs the same motor skill as the subgoal policy of the
episode loop.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common.goal_graph import AbstractState, GoalGraph
from services.blocks import geometry as g
from services.blocks.abstraction import touches_platform
from services.blocks.env import BlockEnv


@dataclass(frozen=True)
class Target:
    """One block of a build plan: kind, side ('left', 'right', 'centre'), layer index and
    the structure index the platform shows once it is placed."""

    kind: str
    side: str
    layer: int
    structure: int


@dataclass(frozen=True)
class OracleResult:
    """The outcome of one oracle episode."""

    goal: int
    success: bool
    steps: int
    disagreements: int
    failed_picks: int
    progress: float
    left_workspace: bool


def build_plan(graph: GoalGraph, goal: int) -> list[Target]:
    """The blocks of ``goal`` in build order with the structure reached after each."""
    targets: list[Target] = []
    built: list[str] = []
    for layer_index, name in enumerate(graph.structures[goal]):
        layer = graph.layers[name]
        if layer.blocks == 2:
            single = next(n for n in layer.completes if n[0] != "_")
            steps = [(single, "left"), (name, "right")]
        elif name[0] != "_":
            steps = [(name, "left")]
        elif name[-1] != "_":
            steps = [(name, "right")]
        else:
            steps = [(name, "centre")]
        for step_name, side in steps:
            structure = graph.index(tuple(built + [step_name]))
            targets.append(Target(layer.block, side, layer_index, structure))
        built.append(name)
    return targets


def target_xy(target: Target, poses: list[g.BlockPose]) -> tuple[float, float]:
    """Where the centre of ``target``'s block should land, from the blocks below it."""
    xc, yc = g.PLATFORM_CENTER
    offset = {"left": -g.CUBE_SIDE_OFFSET, "right": g.CUBE_SIDE_OFFSET, "centre": 0.0}[target.side]
    if target.layer == 0:
        return xc, yc + offset
    below = sorted(
        (p for p in poses if touches_platform(p) and g.layer_of(p.position[2]) == target.layer - 1),
        key=lambda p: float(p.position[1]),
    )
    if not below:
        return xc, yc + offset
    if len(below) == 2:
        if target.side == "centre":
            mid = (below[0].position[:2] + below[1].position[:2]) / 2
            return float(mid[0]), float(mid[1])
        support = below[0] if target.side == "left" else below[1]
        return float(support.position[0]), float(support.position[1])
    x, y = below[0].position[:2]
    return float(x), float(y) + offset


class Oracle:
    """Builds goals on a ``BlockEnv`` with pick/place pixels computed from true poses."""

    def __init__(self, env: BlockEnv) -> None:
        self.env = env
        self.graph = env.graph

    def pick_pixel(self, kind: str) -> tuple[int, int] | None:
        """The pixel at the centre of the free block of ``kind`` nearest the platform."""
        centre = np.array(g.PLATFORM_CENTER)
        free = [
            p
            for p in self.env.poses()
            if p.kind == kind and not touches_platform(p) and g.in_workspace(*p.position[:2])
        ]
        if not free:
            return None
        best = min(free, key=lambda p: float(np.linalg.norm(p.position[:2] - centre)))
        return g.world_to_pixel(*best.position[:2])

    def place_pixel(
        self, target: Target, bottom_shift: Sequence[float] = (0.0, 0.0)
    ) -> tuple[int, int]:
        """The pixel that lands the held block's centre nearest to the target; a bottom
        layer's target is first moved by ``bottom_shift`` (x, y) metres."""
        held = self.env.held
        if held is None:
            raise RuntimeError("place_pixel needs a held block")
        tx, ty = target_xy(target, self.env.poses())
        if target.layer == 0:
            tx, ty = tx + bottom_shift[0], ty + bottom_shift[1]
        return g.world_to_pixel(tx - held.offset[0], ty - held.offset[1])

    def run(self, goal: int, max_steps: int = 25) -> OracleResult:
        """Reset the env for ``goal`` and build it in at most ``max_steps`` actions (25 is
        the episode limit (m + 1) * H of docs/reference.md)."""
        env = self.env
        env.reset(goal)
        plan = build_plan(self.graph, goal)
        path = [t.structure for t in plan]
        done = 0  # blocks of the plan in place
        steps = disagreements = failed_picks = 0
        while done < len(plan) and steps < max_steps:
            target = plan[done]
            placing = env.holding
            if placing:
                env.step(*self.place_pixel(target))
            else:
                pixel = self.pick_pixel(target.kind)
                if pixel is None:
                    break
                env.step(*pixel)
                failed_picks += not env.holding
            steps += 1
            if env.left_workspace():
                break
            intent = target.structure if placing else path[done - 1] if done else self.graph.root
            state = env.abstract_state()
            if state == AbstractState(intent, False):
                done += placing
                continue
            disagreements += 1
            if state.flag or (state.structure not in path and state.structure != self.graph.root):
                break
            done = path.index(state.structure) + 1 if state.structure in path else 0
        state = env.abstract_state()
        left = env.left_workspace()
        success = state == AbstractState(goal, False) and not env.holding and not left
        return OracleResult(
            goal, success, steps, disagreements, failed_picks, env.progress(goal), left
        )


NO_BLOCK_PIXEL = (0, 0)
"""Where the oracle's subgoal policy picks when no free block of the needed kind is left: the
workspace's corner, where no block spawns (an empty pick unless one was knocked there)."""


def next_target(graph: GoalGraph, subgoal: int, built: int) -> Target:
    """The block to add towards ``subgoal`` when the platform holds ``built`` (structure
    indices). The first layer where they differ decides: the missing side of a pair that
    holds one of its blocks, else that layer's first block in the build plan. When
    ``built`` is not on the way to ``subgoal`` (another layer in the way, or nothing to
    add), the subgoal's last block."""
    want, have = graph.structures[subgoal], graph.structures[built]
    plan = build_plan(graph, subgoal)
    for index, name in enumerate(want):
        got = have[index] if index < len(have) else None
        if got == name:
            continue
        layer = graph.layers[name]
        if got is None:
            return next(t for t in plan if t.layer == index)
        if layer.blocks == 2 and got in layer.completes:
            side = "right" if got[0] != "_" else "left"
            return Target(layer.block, side, index, subgoal)
        break
    return plan[-1]


def moved_pixel(pixel: tuple[int, int], rng: np.random.Generator, reach: int) -> tuple[int, int]:
    """``pixel`` moved by a uniform integer draw from -reach..reach in x and y, kept on
    the image. It draws even for reach 0, so a collection's sequence of draws does not
    depend on which places are jittered."""
    dx, dy = rng.integers(-reach, reach + 1, size=2)
    top = g.IMAGE_SIZE - 1
    return int(np.clip(pixel[0] + dx, 0, top)), int(np.clip(pixel[1] + dy, 0, top))
