"""The scripted oracle as the subgoal policy of the episode loop (Algorithm 1): the planner
picks each subgoal from the abstraction's reading, and the oracle adds the block that
subgoal names. With a learned abstraction, its reading alone decides what is built next.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from services.actor.episode_loop import PolicyInput
from services.actor.episode_pool import Choose
from services.blocks.env import BlockEnv
from services.blocks.oracle import NO_BLOCK_PIXEL, Oracle, moved_pixel, next_target


def subgoal_policy(env: BlockEnv, place_jitter_px: int = 0, jitter_seed: int = 0) -> Choose:
    """The oracle as the subgoal policy of the episode loop on ``env`` alone: pick a free
    block of the kind ``next_target`` names, or place the held block where it belongs (on
    the blocks actually below it). ``PolicyInput.goal`` is the subgoal, which the planner
    chose from the abstraction's reading; which block it still lacks is read from the true
    poses, as the oracle reads every pixel from them (and a learned policy from its
    heightmap). With ``place_jitter_px`` > 0 every place pixel is moved by up to that many
    pixels in x and y (``moved_pixel``), a policy that places about where it means to. The
    draws are seeded by ``jitter_seed`` and the episode's number (``env.resets``), so an
    episode's jitter does not depend on what earlier episodes did."""
    if place_jitter_px < 0:
        raise ValueError(f"place_jitter_px must be >= 0, got {place_jitter_px}")
    bot = Oracle(env)
    drawn_for, rng = 0, None  # the reset the draws are for, and their generator

    def choose(inputs: Sequence[PolicyInput]) -> list[tuple[int, int]]:
        nonlocal drawn_for, rng
        if len(inputs) != 1:
            raise ValueError(f"the oracle acts on one env, got {len(inputs)} inputs")
        (p,) = inputs
        target = next_target(env.graph, p.goal, env.abstract_state().structure)
        if p.observation.holding:
            pixel = bot.place_pixel(target)
            if not place_jitter_px:
                return [pixel]
            if rng is None or drawn_for != env.resets:
                drawn_for, rng = env.resets, np.random.default_rng([jitter_seed, env.resets])
            return [moved_pixel(pixel, rng, place_jitter_px)]
        return [bot.pick_pixel(target.kind) or NO_BLOCK_PIXEL]

    return choose
