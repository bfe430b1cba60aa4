"""The ActRequest of a batch of policy inputs and their draws, and back: what crosses from an
actor to the inference role with ``cluster.inference = "central"``.

Images travel in metres as float32, exactly as the actor's own network would read them, and
each draw as its noise std (float64) and seed, so the inference role computes the same
pixels. ``request_inputs`` checks what the wire cannot: every structure and goal index
against the run's graph (the batch size is bounded by the bytes the role decodes).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from common.episode import Observation
from common.goal_graph import AbstractState, GoalGraph
from common.wire import ActRequest
from services.actor.episode_loop import PolicyInput
from services.actor.policy import Draw


def act_request(
    request_id: int, inputs: Sequence[PolicyInput], draws: Sequence[Draw]
) -> ActRequest:
    """The request for the pixels of ``inputs`` under ``draws`` (none with a random pixel)."""
    if len(draws) != len(inputs) or any(d.pixel is not None for d in draws):
        raise ValueError("need one draw without a random pixel per input")
    return ActRequest(
        request_id,
        heightmaps=np.stack([np.asarray(p.observation.heightmap, np.float32) for p in inputs]),
        in_hands=np.stack([np.asarray(p.observation.in_hand, np.float32) for p in inputs]),
        holding=np.array([bool(p.observation.holding) for p in inputs], np.bool_),
        structures=np.array([p.state.structure for p in inputs], np.int16),
        flags=np.array([bool(p.state.flag) for p in inputs], np.bool_),
        goals=np.array([p.goal for p in inputs], np.int16),
        noise_std=np.array([d.noise_std for d in draws], np.float64),
        noise_seeds=np.array([d.noise_seed for d in draws], np.int64),
    )


def request_inputs(request: ActRequest, graph: GoalGraph) -> tuple[list[PolicyInput], list[Draw]]:
    """The inputs and draws of a decoded (so validated) request; raises ValueError for an
    index outside ``graph``."""
    for name in ("structures", "goals"):
        top = int(getattr(request, name).max())
        if top >= len(graph):
            raise ValueError(f"{name} index {top} outside the graph's {len(graph)} structures")
    inputs = [
        PolicyInput(
            Observation(request.heightmaps[i], request.in_hands[i], bool(request.holding[i])),
            AbstractState(int(request.structures[i]), bool(request.flags[i])),
            int(request.goals[i]),
        )
        for i in range(request.size)
    ]
    draws = [
        Draw(noise_std=float(std), noise_seed=int(seed))
        for std, seed in zip(request.noise_std, request.noise_seeds, strict=True)
    ]
    return inputs, draws
