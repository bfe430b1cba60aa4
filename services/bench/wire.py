"""Wire-format benchmark on synthetic block-scene episodes (numpy only, no PyBullet).

Scenes follow the geometry of docs/reference.md: a flat table at 0 m, the platform
box 0.01 m high, cubes (9x9 px, 0.03 m), bricks (9x27 px, long axis along y) and roofs
(9x25 px, ridge along y) loose on the table or stacked on the platform. An episode builds an
end goal block by block (pick, place; some places miss and drop the block on the table), so
consecutive heightmaps differ by one block, as in real episodes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.episode import (
    HEIGHTMAP_SIZE,
    IN_HAND_MAX_M,
    IN_HAND_SIZE,
    Episode,
    quantize,
    reference_heightmap_max_m,
)
from common.goal_graph import GoalGraph, default_graph
from common.wire import EpisodeMessage, decode, encode
from services.blocks import geometry as g

RES_M = g.RES
WORKSPACE_X0 = g.WORKSPACE_X[0]
WORKSPACE_Y0 = g.WORKSPACE_Y[0]
PLATFORM_H = g.PLATFORM_TOP
BLOCK_H = g.LAYER_HEIGHT
ROOF_H = g.shape("roof").size[2]
MISS_PROB = 0.15
HEIGHTMAP_MAX_M = reference_heightmap_max_m(5)  # height-5 goals, as built below
FOOTPRINTS = {
    kind: (round(g.shape(kind).size[0] / RES_M), round(g.shape(kind).size[1] / RES_M))
    for kind in ("cube", "brick", "roof")
}
"""Block footprint in pixels (along x, along y), from the domain's shapes."""
TARGET_TRANSITIONS_PER_S = 20_000
TARGET_BYTES_PER_TRANSITION = 3_000
REPEATS = 3


def _px(x_m: float) -> float:
    return (x_m - WORKSPACE_X0) / RES_M


def _py(y_m: float) -> float:
    return (y_m - WORKSPACE_Y0) / RES_M


def _edge(pixels: float) -> int:
    """A rectangle edge in pixels, half-way coordinates rounded up (float noise aside)."""
    return math.floor(pixels + 0.5 + 1e-9)


PLATFORM_PX = (_edge(_px(g.PLATFORM_X[0])), _edge(_px(g.PLATFORM_X[1])))
PLATFORM_PY = (_edge(_py(g.PLATFORM_Y[0])), _edge(_py(g.PLATFORM_Y[1])))
PLATFORM_CENTRE = (sum(PLATFORM_PX) // 2, sum(PLATFORM_PY) // 2)


@dataclass
class Block:
    """A block in a scene: kind, centre pixel, and the height of its base in metres."""

    kind: str
    cx: int
    cy: int
    base_m: float

    def box(self) -> tuple[int, int, int, int]:
        """Pixel rectangle x0, x1, y0, y1 (half-open)."""
        fx, fy = FOOTPRINTS[self.kind]
        return self.cx - fx // 2, self.cx - fx // 2 + fx, self.cy - fy // 2, self.cy - fy // 2 + fy


def _profile(kind: str) -> np.ndarray:
    """Height above the block's base over its footprint (metres)."""
    fx, fy = FOOTPRINTS[kind]
    if kind != "roof":
        return np.full((fx, fy), BLOCK_H, dtype=np.float32)
    dx = np.abs(np.arange(fx, dtype=np.float32) - (fx - 1) / 2)
    ridge = ROOF_H * (1.0 - dx / (fx / 2))
    return np.repeat(ridge[:, None], fy, axis=1)


_PROFILES = {kind: _profile(kind) for kind in FOOTPRINTS}


def render(blocks: list[Block]) -> np.ndarray:
    """The heightmap (metres, float32, x along the first axis) of the table, platform and blocks."""
    hm = np.zeros((HEIGHTMAP_SIZE, HEIGHTMAP_SIZE), dtype=np.float32)
    hm[PLATFORM_PX[0] : PLATFORM_PX[1], PLATFORM_PY[0] : PLATFORM_PY[1]] = PLATFORM_H
    for block in blocks:
        x0, x1, y0, y1 = block.box()
        region = hm[x0:x1, y0:y1]
        np.maximum(region, block.base_m + _PROFILES[block.kind], out=region)
    return hm


def crop(hm: np.ndarray, cx: int, cy: int) -> np.ndarray:
    """The IN_HAND_SIZE square of ``hm`` centred on pixel (cx, cy), zero outside the map."""
    half = IN_HAND_SIZE // 2
    padded = np.pad(hm, half)
    return padded[cx : cx + IN_HAND_SIZE, cy : cy + IN_HAND_SIZE]


def _overlaps(a: tuple[int, int, int, int], b: tuple[int, int, int, int], gap: int) -> bool:
    return not (
        a[1] + gap <= b[0] or b[1] + gap <= a[0] or a[3] + gap <= b[2] or b[3] + gap <= a[2]
    )


def _free_spot(
    rng: np.random.Generator, kind: str, taken: list[Block], tries: int = 200
) -> tuple[int, int] | None:
    """A table position for ``kind`` off the platform and >= 6 px (2 cm) from other blocks,
    or None if ``tries`` random positions all collide."""
    fx, fy = FOOTPRINTS[kind]
    platform = (PLATFORM_PX[0], PLATFORM_PX[1], PLATFORM_PY[0], PLATFORM_PY[1])
    for _ in range(tries):
        cx = int(rng.integers(fx // 2, HEIGHTMAP_SIZE - fx + fx // 2))
        cy = int(rng.integers(fy // 2, HEIGHTMAP_SIZE - fy + fy // 2))
        box = Block(kind, cx, cy, 0.0).box()
        if not _overlaps(box, platform, 2) and not any(
            _overlaps(box, other.box(), 6) for other in taken
        ):
            return cx, cy
    return None


def _layout(rng: np.random.Generator, kinds: list[str]) -> list[Block]:
    """Non-overlapping table positions for blocks of ``kinds`` (retrying whole layouts)."""
    for _ in range(100):
        blocks: list[Block] = []
        for kind in kinds:
            spot = _free_spot(rng, kind, blocks)
            if spot is None:
                break
            blocks.append(Block(kind, *spot, 0.0))
        else:
            return blocks
    raise RuntimeError(f"no table layout found for blocks {kinds}")


def _targets(graph: GoalGraph, goal: int) -> list[Block]:
    """Where each block of the goal structure sits on the platform, bottom first."""
    cx, cy = PLATFORM_CENTRE
    offset = round(g.CUBE_SIDE_OFFSET / RES_M)
    out = []
    for level, name in enumerate(graph.structures[goal]):
        base = PLATFORM_H + BLOCK_H * level
        layer = graph.layers[name]
        if layer.blocks == 2:
            out += [
                Block(layer.block, cx, cy - offset, base),
                Block(layer.block, cx, cy + offset, base),
            ]
        elif name[1] != "_":  # centred: brick, roof
            out.append(Block(layer.block, cx, cy, base))
        else:  # one cube: "c__" on the left (-y), "__c" on the right
            out.append(Block(layer.block, cx, cy + (offset if name[0] == "_" else -offset), base))
    return out


def _structure_of(graph: GoalGraph, goal: int, placed: int) -> int:
    """Index of the structure made of the goal's first ``placed`` blocks."""
    layers: list[str] = []
    left = placed
    for name in graph.structures[goal]:
        if left == 0:
            break
        layer = graph.layers[name]
        if layer.blocks > left:
            layers.append(next(n for n in layer.completes if graph.layers[n].canonical))
            break
        layers.append(name)
        left -= layer.blocks
    return graph.index(tuple(layers))


def synthetic_episode(rng: np.random.Generator, steps: int, graph: GoalGraph) -> Episode:
    """An episode of ``steps`` pick/place actions building a random height-5 end goal."""
    goal = int(rng.choice(graph.end_goals(graph.max_height)))
    targets = _targets(graph, goal)
    # blocks[k] is where the goal's block k is now; None while held
    blocks: list[Block | None] = list(_layout(rng, [t.kind for t in targets]))
    placed = 0
    held: int | None = None
    in_hand = np.zeros((IN_HAND_SIZE, IN_HAND_SIZE), dtype=np.float32)

    heightmaps, in_hands, holding, structures, actions, subgoals = [], [], [], [], [], []

    def observe() -> None:
        heightmaps.append(quantize(render([b for b in blocks if b is not None]), HEIGHTMAP_MAX_M))
        in_hands.append(quantize(in_hand, IN_HAND_MAX_M))
        holding.append(held is not None)
        structures.append(_structure_of(graph, goal, placed))

    observe()
    for _ in range(steps):
        if held is None:
            if placed == len(targets):
                placed -= 1  # complete: take the top block off again
            held = placed
            pick = blocks[held]
            in_hand = (
                crop(render([b for b in blocks if b is not None]), pick.cx, pick.cy) - pick.base_m
            )
            blocks[held] = None
            actions.append((pick.cx, pick.cy))
        else:
            target = targets[held]
            miss = None
            if rng.random() < MISS_PROB:
                miss = _free_spot(rng, target.kind, [b for b in blocks if b is not None])
            if miss is not None:
                blocks[held] = Block(target.kind, *miss, 0.0)
            else:
                blocks[held] = target
                placed += 1
            actions.append((blocks[held].cx, blocks[held].cy))
            held = None
            in_hand = np.zeros_like(in_hand)
        subgoals.append(_structure_of(graph, goal, min(placed + 1, len(targets))))
        observe()

    n_obs = steps + 1
    return Episode(
        end_goal=goal,
        heightmaps=np.stack(heightmaps),
        in_hands=np.stack(in_hands),
        holding=np.array(holding, dtype=np.bool_),
        structures=np.array(structures, dtype=np.int16),
        flags=np.zeros(n_obs, dtype=np.bool_),
        left_workspace=np.zeros(n_obs, dtype=np.bool_),
        actions=np.array(actions, dtype=np.int16).reshape(steps, 2),
        subgoals=np.array(subgoals, dtype=np.int16),
        meta={"goal_height": graph.height(goal)},
    )


def _raw_bytes(ep: Episode) -> int:
    return sum(getattr(ep, name).nbytes for name in Episode.FIELDS)


def _best_of(fn: Callable[[], Any]) -> tuple[float, float, Any]:
    """Run ``fn`` REPEATS times; the lowest wall and thread-CPU seconds, and its last result."""
    walls, cpus = [], []
    for _ in range(REPEATS):
        w0, c0 = time.perf_counter(), time.thread_time()
        result = fn()
        cpus.append(time.thread_time() - c0)
        walls.append(time.perf_counter() - w0)
    return min(walls), min(cpus), result


def _rates(wall: float, cpu: float, raw: int, messages: int, transitions: int) -> dict[str, float]:
    return {
        "wall_s": round(wall, 6),
        "cpu_s": round(cpu, 6),
        "mb_per_s": round(raw / 1e6 / cpu, 1),
        "messages_per_s": round(messages / cpu, 1),
        "transitions_per_s": round(transitions / cpu, 1),
    }


def run_wire_bench(episodes: int, steps_per_episode: int, seed: int) -> dict[str, Any]:
    """Encode and decode ``episodes`` synthetic EpisodeMessages on this thread; the figures."""
    if episodes < 1 or steps_per_episode < 1:
        raise ValueError(
            f"episodes and steps_per_episode must be >= 1, got {episodes}, {steps_per_episode}"
        )
    rng = np.random.default_rng(seed)
    graph = default_graph()
    messages = [
        EpisodeMessage(
            episode=synthetic_episode(rng, steps_per_episode, graph),
            actor_id=0,
            policy_version=i // 10,
            seed=seed,
            actor_env_steps=(i + 1) * steps_per_episode,
            episode_index=i,
            progress=0.0,
            heightmap_max_m=HEIGHTMAP_MAX_M,
        )
        for i in range(episodes)
    ]
    transitions = episodes * steps_per_episode
    raw = sum(_raw_bytes(m.episode) for m in messages)

    enc_wall, enc_cpu, blobs = _best_of(lambda: [encode(m) for m in messages])
    dec_wall, dec_cpu, decoded = _best_of(lambda: [decode(b, expect=EpisodeMessage) for b in blobs])
    if not np.array_equal(decoded[-1].episode.heightmaps, messages[-1].episode.heightmaps):
        raise RuntimeError("decoded heightmaps differ from the encoded ones")

    wire = sum(len(b) for b in blobs)
    enc = _rates(enc_wall, enc_cpu, raw, episodes, transitions)
    dec = _rates(dec_wall, dec_cpu, raw, episodes, transitions)
    per_transition = wire / transitions
    return {
        "bench": "wire",
        "episodes": episodes,
        "steps_per_episode": steps_per_episode,
        "seed": seed,
        "transitions": transitions,
        "raw_bytes_per_transition": round(raw / transitions, 1),
        "wire_bytes_per_transition": round(per_transition, 1),
        "compression_ratio": round(raw / wire, 2),
        "encode": enc,
        "decode": dec,
        "timing": f"best of {REPEATS} passes, rates from thread CPU time, one thread",
        "targets_met": {
            "encode_transitions_per_s": enc["transitions_per_s"] >= TARGET_TRANSITIONS_PER_S,
            "decode_transitions_per_s": dec["transitions_per_s"] >= TARGET_TRANSITIONS_PER_S,
            "wire_bytes_per_transition": per_transition <= TARGET_BYTES_PER_TRANSITION,
        },
    }
