"""Collecting (side view, abstract state) pairs from scripted builds of random goals.

A scene resets the environment for a goal drawn uniformly from the goals of Λ_H, with
small yaw noise on every spawned block, and builds it with the scripted oracle's pick and
place pixels (``services.blocks.oracle``), recording the side view and the privileged
abstract state at reset and after every action. The oracle builds on the platform's centre
line, a pair left block first, and places exactly; a learned policy does none of these, so
here the bottom layer lands shifted by up to ``footprint_shift_m`` (x, y; drawn per scene;
the side view sees an x shift as depth), each pair is built right block first with
probability 1/2, and every place pixel is moved by up to ``place_jitter_px`` in x and y.
With probability ``wrong_place_prob`` a place is moved by up to ``wrong_place_px``
instead, which gives misaligned, cluttered, fallen and over-the-edge (flagged) states.
The upper layers follow the blocks actually below. The build follows
the oracle's rules: it carries on from a state it reads on its path and ends the scene at a
flagged state, a structure off its path, a block out of the workspace, the goal or the step
limit, so every scene ends in the state that stopped it. With ``cross_view`` every frame
also holds the cross view (``heightmap.cross_view``), which sees across what the side view
sees as depth; the scenes are those without it.

A build passes through its low layers on the way up and a scene ends at its first flagged
state, so tall states are rare (1% of the pairs at height 5 of Λ5). With ``tall_share`` that
share of the scenes are tall scenes: the goal is drawn from the goals taller than
``tall_from_height`` (K), the first K layers are built with place jitter and no wrong
places, and nothing is recorded until the scene first reaches a state of height K; from
there on it runs and records like any other scene. With ``tall_share`` 0 the scenes are
those of a collection without the option, pair for pair.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from common.goal_graph import AbstractState, GoalGraph
from services.abstraction.dataset import ChunkWriter
from services.blocks.env import BlockEnv
from services.blocks.heightmap import SIDE_SUPERSAMPLE, checked_supersample
from services.blocks.oracle import Oracle, Target, build_plan, moved_pixel

TALL_FROM_HEIGHT = 3
"""The height a tall scene records from unless told; the only value without a tall share."""


@dataclass(frozen=True)
class CollectOptions:
    """Settings of a collection (recorded in the manifest)."""

    max_height: int = 2
    seed: int = 0
    wrong_place_prob: float = 0.2
    wrong_place_px: int = 12  # 12 px = 4 cm
    place_jitter_px: int = 2  # every place, in x and y; a stacked cube may stray 2.25 px
    footprint_shift_m: tuple[float, float] = (0.02, 0.01)  # bottom layer, per scene
    yaw_noise_rad: float = 0.05
    max_steps: int = 25  # per scene: the episode limit (m + 1) * H of docs/reference.md
    side_supersample: int = SIDE_SUPERSAMPLE  # rays per side-view pixel side
    cross_view: bool = False  # also record the side view turned a right angle
    tall_share: float = 0.0  # of the scenes, recorded only from height tall_from_height
    tall_from_height: int = TALL_FROM_HEIGHT  # fingerprinted: one value without a share

    def __post_init__(self) -> None:
        if not 0.0 <= self.wrong_place_prob <= 1.0:
            raise ValueError(f"wrong_place_prob must be in 0..1, got {self.wrong_place_prob}")
        if not 0.0 <= self.tall_share <= 1.0:
            raise ValueError(f"tall_share must be in 0..1, got {self.tall_share}")
        if self.tall_share == 0 and self.tall_from_height != TALL_FROM_HEIGHT:
            raise ValueError("a tall-from height is for a tall share above 0")
        if self.tall_share > 0 and not 1 <= self.tall_from_height < self.max_height:
            raise ValueError(
                f"the tall-from height (default {TALL_FROM_HEIGHT}) must be at least 1 and below"
                f" the max height {self.max_height}, got {self.tall_from_height}"
            )
        lengths = (self.wrong_place_px, self.place_jitter_px, self.yaw_noise_rad)
        if min(*lengths, *self.footprint_shift_m) < 0:
            raise ValueError("placement noise, shifts and yaw noise must be >= 0")
        if self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        checked_supersample(self.side_supersample)


@dataclass(frozen=True)
class Frame:
    """One recorded pair: the side view in metres (with the cross view, both stacked), the
    privileged state, how far (m) its reading sits from a rule's boundary
    (``Reading.margin_m``) and which rule that is."""

    image: np.ndarray
    state: AbstractState
    margin_m: float
    margin_rule: str = ""


def read_frame(env: BlockEnv, supersample: int, cross_view: bool = False) -> Frame:
    """The current scene's side view (``supersample`` rays per pixel side; with
    ``cross_view`` and the cross view) and reading."""
    reading = env.reading()
    image = env.side_views(supersample, cross_view)
    return Frame(image, reading.state, reading.margin_m, reading.margin_rule)


def shuffled_pairs(graph: GoalGraph, plan: list[Target], rng: np.random.Generator) -> list[Target]:
    """``plan`` with each pair layer built right block first with probability 1/2."""
    out = list(plan)
    for i, (first, second) in enumerate(itertools.pairwise(plan)):
        if first.layer == second.layer and rng.random() < 0.5:
            *below, single = graph.structures[first.structure]
            mirrored = graph.index((*below, single[::-1]))  # c__ -> __c
            out[i] = replace(first, side="right", structure=mirrored)
            out[i + 1] = replace(second, side="left")
    return out


def scene_steps(
    env: BlockEnv,
    goal: int,
    rng: np.random.Generator,
    options: CollectOptions,
    exact_layers: int = 0,
) -> Iterator[None]:
    """One scripted build of ``goal`` (see the module docstring), yielding at reset and
    after every action, when ``env`` holds the state to record. The places of the first
    ``exact_layers`` layers are never wrong ones (a tall scene's)."""
    graph = env.graph
    bot = Oracle(env)
    env.reset(goal)
    yield
    plan = shuffled_pairs(graph, build_plan(graph, goal), rng)
    shift = rng.uniform(-1.0, 1.0, 2) * np.array(options.footprint_shift_m)
    path = [t.structure for t in plan]
    done = 0
    for _ in range(options.max_steps):
        if done == len(plan):
            return
        target = plan[done]
        placing = env.holding
        if placing:
            wrong = target.layer >= exact_layers and rng.random() < options.wrong_place_prob
            reach = options.wrong_place_px if wrong else options.place_jitter_px
            pixel = moved_pixel(bot.place_pixel(target, shift), rng, reach)
        else:
            found = bot.pick_pixel(target.kind)
            if found is None:
                return
            pixel = found
        env.step(*pixel)
        yield
        if env.left_workspace():
            return
        intent = target.structure if placing else path[done - 1] if done else graph.root
        state = env.abstract_state()
        if state == AbstractState(intent, False):
            done += placing
            continue
        if state.flag or (state.structure not in path and state.structure != graph.root):
            return
        done = path.index(state.structure) + 1 if state.structure in path else 0


def scripted_env(graph: GoalGraph, options: CollectOptions) -> BlockEnv:
    """The simulator the scripted builds of ``options`` run in (seeded by the collection,
    yaw noise on reset), so every walk of ``scripted_states`` meets the same scenes."""
    return BlockEnv(graph, seed=options.seed, reset_yaw_noise=options.yaw_noise_rad)


def tall_goals(graph: GoalGraph, options: CollectOptions) -> list[int]:
    """The goals a tall scene draws from (those taller than ``tall_from_height``);
    ValueError when a tall share asks for them and there are none."""
    low = options.tall_from_height
    goals = [i for i in graph.goals(options.max_height) if graph.height(i) > low]
    if options.tall_share > 0 and not goals:
        raise ValueError(f"no goal of Λ{options.max_height} is taller than {low}")
    return goals


def scripted_states(env: BlockEnv, options: CollectOptions) -> Iterator[int]:
    """The scripted builds of random goals that ``collect`` records, without end, in
    ``scripted_env``'s simulator: yields the scene id at every state to record, when
    ``env`` holds it. A tall scene yields from its first state of height
    ``tall_from_height`` on."""
    graph = env.graph
    goals = graph.goals(options.max_height)
    low = options.tall_from_height
    tall = tall_goals(graph, options)
    rng = np.random.default_rng([options.seed, 1])
    for scene in itertools.count():
        is_tall = options.tall_share > 0 and rng.random() < options.tall_share
        pool = tall if is_tall else goals
        goal = pool[int(rng.integers(len(pool)))]
        recording = not is_tall
        for _ in scene_steps(env, goal, rng, options, low if is_tall else 0):
            recording = recording or graph.height(env.abstract_state().structure) >= low
            if recording:
                yield scene


def collect(
    out: Path,
    graph: GoalGraph,
    pairs: int,
    options: CollectOptions,
    chunk: int = 5000,
    on_pair: Callable[[Frame, int], None] | None = None,
) -> dict:
    """Collect ``pairs`` pairs into the data folder ``out``; returns its manifest.
    ``on_pair`` sees every stored frame with its scene id."""
    if pairs < 1:
        raise ValueError(f"pairs must be >= 1, got {pairs}")
    goals = graph.goals(options.max_height)
    tall_goals(graph, options)  # refused before the folder is made
    settings = {**asdict(options), "source": "scripted", "goals": len(goals)}
    writer = ChunkWriter(out, graph, chunk, settings)
    with scripted_env(graph, options) as env:
        for stored, scene in enumerate(scripted_states(env, options), 1):
            frame = read_frame(env, options.side_supersample, options.cross_view)
            writer.add(frame.image, frame.state, scene, frame.margin_m, frame.margin_rule)
            if on_pair is not None:
                on_pair(frame, scene)
            if stored == pairs:
                break
    writer.flush()
    return writer.manifest
