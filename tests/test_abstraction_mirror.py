"""Mirror symmetry of the side view and the abstraction: a pair flipped left to right is
the pair of the mirrored scene (``mirror_table``)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from common.goal_graph import GoalGraph, default_graph, novel_graph
from services.abstraction.collect import CollectOptions, read_frame, scene_steps
from services.blocks import geometry as g
from services.blocks.abstraction import read_structure
from services.blocks.env import BlockEnv
from services.blocks.heightmap import side_view, solid

REFLECT_Y = np.diag([1.0, -1.0, 1.0])


def mirror_table(graph: GoalGraph) -> np.ndarray:
    """int64 (N,): the index of each structure's mirror image left to right (y reflected
    about the platform's centre), every layer read backwards."""
    mirrored = (tuple(layer[::-1] for layer in s) for s in graph.structures)
    return np.array([graph.index(",".join(s)) for s in mirrored], dtype=np.int64)


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def mirrored(pose: g.BlockPose) -> g.BlockPose:
    """The pose reflected in the vertical plane through the platform's centre along x."""
    position = pose.position.copy()
    position[1] = 2 * g.PLATFORM_CENTER[1] - position[1]
    return g.BlockPose(pose.kind, position, REFLECT_Y @ pose.rotation @ REFLECT_Y)


@pytest.mark.parametrize("graph", [default_graph(), novel_graph("t,y")], ids=["base", "t,y"])
def test_a_mirrored_scene_shows_the_flipped_side_view_and_reads_the_mirrored_state(
    graph: GoalGraph,
) -> None:
    view, options = side_view(4), CollectOptions(max_height=3, seed=3, wrong_place_prob=0.3)
    rng = np.random.default_rng(0)
    goals = graph.goals(3)
    frames = changed = 0
    with BlockEnv(graph, seed=3, reset_yaw_noise=0.05) as env:
        for _ in range(10):
            goal = goals[int(rng.integers(len(goals)))]
            for _ in scene_steps(env, goal, rng, options):
                frame = read_frame(env, options.side_supersample)
                poses = [mirrored(p) for p in env.poses()]
                image = view.render([solid(p.kind, p.position, p.rotation) for p in poses])
                np.testing.assert_allclose(image, frame.image[:, ::-1], atol=1e-6)
                reading = read_structure(graph, poses)
                expected = mirror_table(graph)[frame.state.structure]
                assert (reading.state.structure, reading.state.flag) == (expected, frame.state.flag)
                assert reading.margin_m == pytest.approx(frame.margin_m, abs=1e-9)
                assert reading.margin_rule == frame.margin_rule
                frames, changed = frames + 1, changed + int(expected != frame.state.structure)
    assert frames > 50 and changed > 5  # left and right single blocks were among them


def test_the_mirror_table_reads_every_layer_backwards() -> None:
    for graph in (default_graph(), novel_graph("t,y")):
        table = mirror_table(graph)
        assert table.shape == (len(graph),)
        np.testing.assert_array_equal(table[table], np.arange(len(graph)))
        assert all(graph.height(int(table[i])) == graph.height(i) for i in range(len(graph)))
    graph = novel_graph("t,y")
    pairs = [("c__", "__c"), ("c_c,c__", "c_c,__c"), ("_b_,c_c,_r_", "_b_,c_c,_r_")]
    pairs += [("t__", "__t"), ("y_y,__y", "y_y,y__"), ("___", "___")]
    for name, image in pairs:
        assert graph.name(int(mirror_table(graph)[graph.index(name)])) == image
