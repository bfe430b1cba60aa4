"""How precisely a pose-regressing reader would have to read: the exact rules on true
poses with a Gaussian error.

A reader that regresses every block's pose from the side view and applies the privileged
abstraction's rules (``read_structure``) to its estimate is wrong exactly where its error
moves a reading across a rule's boundary. ``pose_noise`` runs the scripted builds of
``collect`` (the same scenes and states as ``collect`` with the same options; no side
view is rendered) and reads every recorded state again with each block's
centre moved by N(0, sigma) on x, y and z and its yaw turned by N(0, yaw_sigma). One
seeded standard-normal draw per block and state is shared by every sigma, scaled by it, so
a sigma reads the same wherever it sits in the list and a larger one moves every block
further along the same direction. The readings are scored against the privileged ones as
a classifier is (``accuracy_report``), so the figures sit beside a classifier's: a
classifier's accuracy reads as the pose error that would give it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.goal_graph import GoalGraph
from services.abstraction.collect import CollectOptions, scripted_env, scripted_states
from services.abstraction.dataset import IMAGE_SIZE, Pairs
from services.abstraction.evaluate import accuracy_report
from services.blocks import geometry as g
from services.blocks.abstraction import read_structure, rule_index


@dataclass(frozen=True)
class PoseError:
    """A pose reader's error: standard deviations of each block's centre (m, on each of x,
    y and z) and of its yaw (rad)."""

    sigma_m: float
    yaw_sigma_rad: float = 0.0

    def __post_init__(self) -> None:
        sigmas = (self.sigma_m, self.yaw_sigma_rad)
        if not all(math.isfinite(v) and v >= 0 for v in sigmas):
            raise ValueError(
                f"pose error sigmas must be finite and >= 0, got {self.sigma_m} m,"
                f" {self.yaw_sigma_rad} rad"
            )


def unit_draws(blocks: int, rng: np.random.Generator) -> np.ndarray:
    """(blocks, 4) standard normals: a centre shift (x, y, z) and a yaw turn per block."""
    return rng.standard_normal((blocks, 4))


def perturbed(
    poses: Sequence[g.BlockPose], error: PoseError, draws: np.ndarray
) -> list[g.BlockPose]:
    """``poses`` with ``error`` scaling each block's ``unit_draws`` row: centre moved, yaw
    turned about z."""
    if draws.shape != (len(poses), 4):
        raise ValueError(f"need ({len(poses)}, 4) draws, got {draws.shape}")
    moved = []
    for pose, draw in zip(poses, draws, strict=True):
        rotation = g.euler_matrix(yaw=float(draw[3]) * error.yaw_sigma_rad) @ pose.rotation
        moved.append(g.BlockPose(pose.kind, pose.position + draw[:3] * error.sigma_m, rotation))
    return moved


def pose_noise(
    graph: GoalGraph,
    states: int,
    options: CollectOptions,
    errors: Sequence[PoseError],
    seed: int = 0,
    on_state: Callable[[int], None] | None = None,
) -> list[dict[str, Any]]:
    """For each of ``errors``, ``accuracy_report`` of the rules on perturbed poses over the
    first ``states`` states of ``options``' scripted collection, with the
    error's sigmas; the draws are seeded by ``seed``. ``on_state`` gets the count of states
    read so far."""
    if states < 1 or not errors:
        raise ValueError(f"need states >= 1 and at least one pose error, got {states}, {errors}")
    rng = np.random.default_rng([seed, 7])  # 7: apart from collect's streams ([seed, 1])
    structures: list[int] = []
    flags: list[bool] = []
    margins: list[float] = []
    rules: list[int] = []
    scenes: list[int] = []
    readings: list[list[tuple[int, bool]]] = [[] for _ in errors]
    with scripted_env(graph, options) as env:
        for scene in scripted_states(env, options):
            reading, poses = env.reading(), env.poses()
            structures.append(reading.state.structure)
            flags.append(reading.state.flag)
            margins.append(reading.margin_m)
            rules.append(rule_index(reading.margin_rule))
            scenes.append(scene)
            draws = unit_draws(len(poses), rng)
            for error, out in zip(errors, readings, strict=True):
                state = read_structure(graph, perturbed(poses, error, draws)).state
                out.append((state.structure, state.flag))
            if on_state is not None:
                on_state(len(scenes))
            if len(scenes) == states:
                break
    blank = np.zeros((1, IMAGE_SIZE, IMAGE_SIZE), np.uint8)  # no side view is rendered
    pairs = Pairs(
        np.broadcast_to(blank, (states, IMAGE_SIZE, IMAGE_SIZE)),
        np.array(structures, np.int16),
        np.array(flags, np.bool_),
        np.array(scenes, np.int32),
        np.array(margins, np.float32),
        np.array(rules, np.int8),
    )
    reports = []
    for error, out in zip(errors, readings, strict=True):
        predicted = np.array(out, dtype=np.int64).reshape(-1, 2)
        report = accuracy_report(graph, pairs, predicted[:, 0], predicted[:, 1].astype(bool))
        reports.append(
            {"sigma_mm": error.sigma_m * 1000.0, "yaw_sigma_rad": error.yaw_sigma_rad, **report}
        )
    return reports
