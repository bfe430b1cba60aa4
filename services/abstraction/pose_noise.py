"""How precisely a pose-regressing reader would have to read: the exact rules on true
poses with a Gaussian error.

A reader that regresses every block's pose from the side view and applies the privileged
abstraction's rules (``read_structure``) to its estimate is wrong exactly where its error
moves a reading across a rule's boundary. ``pose_noise`` runs the scripted builds of
``collect`` (the same scenes and states as ``collect`` with the same options and all
frames; no side view is rendered) and reads every recorded state again with each block's
centre moved by N(0, sigma) on x, y and z and its yaw turned by N(0, yaw_sigma), one draw
per state and sigma. The readings are scored against the privileged ones as a classifier
is (``accuracy_report``), so the figures sit beside a classifier's: a classifier's
accuracy reads as the pose error that would give it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.goal_graph import GoalGraph
from services.abstraction.collect import CollectOptions, scripted_states
from services.abstraction.dataset import IMAGE_SIZE, Pairs
from services.abstraction.evaluate import accuracy_report
from services.actor import geometry as g
from services.actor.abstraction import RULES, read_structure
from services.actor.env import BlockEnv


@dataclass(frozen=True)
class PoseError:
    """A pose reader's error: standard deviations of each block's centre (m, on each of x,
    y and z) and of its yaw (rad)."""

    sigma_m: float
    yaw_sigma_rad: float = 0.0

    def __post_init__(self) -> None:
        if not (self.sigma_m >= 0 and self.yaw_sigma_rad >= 0):
            raise ValueError(
                f"pose error sigmas must be >= 0, got {self.sigma_m} m, {self.yaw_sigma_rad} rad"
            )


def perturbed(
    poses: Sequence[g.BlockPose], error: PoseError, rng: np.random.Generator
) -> list[g.BlockPose]:
    """``poses`` with ``error`` drawn for each block: centre moved, yaw turned about z."""
    moved = []
    for pose in poses:
        shift = rng.normal(0.0, error.sigma_m, 3) if error.sigma_m else np.zeros(3)
        turn = rng.normal(0.0, error.yaw_sigma_rad) if error.yaw_sigma_rad else 0.0
        rotation = g.euler_matrix(yaw=turn) @ pose.rotation
        moved.append(g.BlockPose(pose.kind, pose.position + shift, rotation))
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
    first ``states`` states of ``options``' scripted collection, with the error's sigmas;
    the draws are seeded by ``seed``. ``on_state`` gets the count of states read so far."""
    if states < 1 or not errors:
        raise ValueError(f"need states >= 1 and at least one pose error, got {states}, {errors}")
    rngs = [np.random.default_rng([seed, 7, i]) for i in range(len(errors))]
    columns: dict[str, list[Any]] = {k: [] for k in ("structures", "flags", "margins", "rules")}
    scenes: list[int] = []
    read: list[list[tuple[int, bool]]] = [[] for _ in errors]
    with BlockEnv(graph, seed=options.seed, reset_yaw_noise=options.yaw_noise_rad) as env:
        for scene in scripted_states(env, options):
            reading, poses = env.reading(), env.poses()
            columns["structures"].append(reading.state.structure)
            columns["flags"].append(reading.state.flag)
            columns["margins"].append(reading.margin_m)
            columns["rules"].append(RULES.index(reading.margin_rule) if reading.margin_rule else -1)
            scenes.append(scene)
            for error, rng, out in zip(errors, rngs, read, strict=True):
                state = read_structure(graph, perturbed(poses, error, rng)).state
                out.append((state.structure, state.flag))
            if on_state is not None:
                on_state(len(scenes))
            if len(scenes) == states:
                break
    blank = np.zeros((1, IMAGE_SIZE, IMAGE_SIZE), np.uint8)  # no side view is rendered
    pairs = Pairs(
        np.broadcast_to(blank, (states, IMAGE_SIZE, IMAGE_SIZE)),
        np.array(columns["structures"], np.int16),
        np.array(columns["flags"], np.bool_),
        np.array(scenes, np.int32),
        np.array(columns["margins"], np.float32),
        np.array(columns["rules"], np.int8),
    )
    reports = []
    for error, out in zip(errors, read, strict=True):
        predicted = np.array(out, dtype=np.int64).reshape(-1, 2)
        report = accuracy_report(graph, pairs, predicted[:, 0], predicted[:, 1].astype(bool))
        reports.append(
            {"sigma_mm": error.sigma_m * 1000.0, "yaw_sigma_rad": error.yaw_sigma_rad, **report}
        )
    return reports
