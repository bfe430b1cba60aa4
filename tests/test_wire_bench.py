"""Synthetic block scenes and the wire benchmark's report."""

from __future__ import annotations

import numpy as np
import pytest

from common.episode import quantize
from common.goal_graph import default_graph
from common.wire import EpisodeMessage, decode, encode
from services.bench.wire import (
    HEIGHTMAP_MAX_M,
    PLATFORM_PX,
    PLATFORM_PY,
    Block,
    crop,
    render,
    run_wire_bench,
    synthetic_episode,
)


def test_platform_rectangle_matches_the_paper() -> None:
    # x 0.555..0.635 and y -0.135..-0.015 at 1/300 m per pixel from (0.35, -0.15)
    assert (PLATFORM_PX, PLATFORM_PY) == ((62, 86), (5, 41))
    hm = render([])
    assert hm[62:86, 5:41].min() == hm[62:86, 5:41].max() == pytest.approx(0.01)
    assert hm.sum() == pytest.approx(0.01 * 24 * 36)


def test_blocks_render_with_their_footprints_and_stack() -> None:
    hm = render([Block("cube", 20, 60, 0.0), Block("brick", 40, 40, 0.0)])
    assert np.all(hm[16:25, 56:65] == np.float32(0.03)) and hm[15, 60] == 0 and hm[25, 60] == 0
    assert np.count_nonzero(hm[30:50, 20:60] == np.float32(0.03)) == 9 * 27
    roof = render([Block("roof", 74, 22, 0.04)])
    ridge = roof[70:79, 22]
    assert ridge[4] == pytest.approx(0.069) and ridge[0] == ridge[8] < ridge[4]
    assert roof[74, 10:35].min() == pytest.approx(0.069)


def test_crop_is_centred_and_zero_padded() -> None:
    hm = render([Block("cube", 4, 4, 0.0)])
    patch = crop(hm, 4, 4)
    assert patch.shape == (24, 24)
    assert np.all(patch[12 - 4 : 12 + 5, 12 - 4 : 12 + 5] == np.float32(0.03))
    assert np.count_nonzero(patch) == 81


@pytest.mark.parametrize("seed", range(5))
def test_synthetic_episode_builds_its_goal(seed: int) -> None:
    graph = default_graph()
    ep = synthetic_episode(np.random.default_rng(seed), 30, graph)
    ep.validate()
    assert graph.height(ep.end_goal) == ep.meta["goal_height"]
    assert np.array_equal(ep.holding, np.arange(31) % 2 == 1)  # pick, place, pick, ...
    assert ep.structures[0] == graph.root
    blocks = [graph.num_blocks(int(s)) for s in ep.structures]
    assert all(abs(b - a) <= 1 for a, b in zip(blocks, blocks[1:], strict=False))
    assert max(blocks) <= graph.num_blocks(ep.end_goal)
    # the platform rectangle never loses its 0.01 m box
    assert ep.heightmaps[:, 62:86, 5:41].min() >= quantize(np.float32(0.01), HEIGHTMAP_MAX_M)


def test_synthetic_episodes_are_deterministic_and_travel() -> None:
    graph = default_graph()
    a = synthetic_episode(np.random.default_rng(7), 10, graph)
    b = synthetic_episode(np.random.default_rng(7), 10, graph)
    assert np.array_equal(a.heightmaps, b.heightmaps) and np.array_equal(a.actions, b.actions)
    msg = EpisodeMessage(
        a,
        actor_id=0,
        policy_version=0,
        seed=7,
        actor_env_steps=10,
        episode_index=0,
        progress=1.0,
        heightmap_max_m=HEIGHTMAP_MAX_M,
    )
    assert np.array_equal(decode(encode(msg)).episode.in_hands, a.in_hands)


def test_report_counts() -> None:
    report = run_wire_bench(episodes=3, steps_per_episode=4, seed=1)
    assert report["transitions"] == 12
    assert report["raw_bytes_per_transition"] > report["wire_bytes_per_transition"] > 0
    assert set(report["encode"]) == {
        "wall_s",
        "cpu_s",
        "mb_per_s",
        "messages_per_s",
        "transitions_per_s",
    }
    with pytest.raises(ValueError, match="episodes"):
        run_wire_bench(episodes=0, steps_per_episode=4, seed=1)
