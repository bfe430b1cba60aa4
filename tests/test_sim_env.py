"""BlockEnv with real physics: picks, places, the abstraction of what physics made, errors."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from common.goal_graph import AbstractState, default_graph
from services.blocks import geometry as g
from services.blocks.abstraction import touches_platform
from services.blocks.env import BlockEnv
from services.blocks.oracle import Oracle
from services.blocks.scene import p

G = default_graph()
XC, YC = g.PLATFORM_CENTER
D = g.CUBE_SIDE_OFFSET


@pytest.fixture
def env() -> Iterator[BlockEnv]:
    with BlockEnv(G, seed=11) as e:
        yield e


def pick(env: BlockEnv, kind: str, dx: float = 0.0) -> None:
    """Pick the first free block of ``kind`` at its centre shifted by ``dx`` along x."""
    pose = next(q for q in env.poses() if q.kind == kind and not touches_platform(q))
    obs = env.step(*g.world_to_pixel(pose.position[0] + dx, pose.position[1]))
    assert obs.holding and env.held is not None and env.held.kind == kind


def place(env: BlockEnv, x: float, y: float) -> None:
    """Place the held block so that its centre lands nearest to (x, y)."""
    off = env.held.offset
    env.step(*g.world_to_pixel(x - off[0], y - off[1]))


def named(name: str, flag: bool = False) -> AbstractState:
    return AbstractState(G.index(name), flag)


def test_reset_spawns_the_goal_blocks_off_an_empty_platform(env: BlockEnv) -> None:
    goal = G.index("c_c,_b_,_r_")
    obs = env.reset(goal)
    assert sorted(q.kind for q in env.poses()) == sorted(G.block_kinds(goal))
    assert not any(touches_platform(q) for q in env.poses())
    assert env.abstract_state() == AbstractState(0, False)
    assert obs.heightmap.shape == (90, 90) and obs.heightmap.dtype == np.float32
    assert obs.in_hand.shape == (24, 24) and not obs.in_hand.any() and not obs.holding
    assert obs.heightmap.max() == pytest.approx(0.03, abs=2e-4)
    assert env.progress(goal) == 0.0 and not env.left_workspace()


def test_brick_centred_on_the_platform_reads_b(env: BlockEnv) -> None:
    goal = G.index("_b_")
    env.reset(goal)
    pick(env, "brick")
    assert env.abstract_state() == AbstractState(0, False)
    place(env, XC, YC)
    assert env.abstract_state() == named("_b_")
    assert env.progress(goal) == 1.0
    px, py = g.world_to_pixel(XC, YC)
    assert env.heightmap()[px, py] == pytest.approx(0.04, abs=5e-4)


def test_cube_to_the_left_reads_c_and_two_cubes_read_c_c(env: BlockEnv) -> None:
    env.reset(G.index("c_c"))
    pick(env, "cube")
    place(env, XC, YC - D)
    assert env.abstract_state() == named("c__")
    cube = next(q for q in env.poses() if touches_platform(q))
    assert cube.position[1] < YC - 0.015
    pick(env, "cube")
    place(env, XC, YC + D)
    assert env.abstract_state() == named("c_c")


def test_cube_alone_on_the_right_reads_right_cube(env: BlockEnv) -> None:
    env.reset(G.index("c__"))
    pick(env, "cube")
    place(env, XC, YC + D)
    assert env.abstract_state() == named("__c")


def test_roof_on_a_brick_reads_b_r(env: BlockEnv) -> None:
    goal = G.index("_b_,_r_")
    env.reset(goal)
    pick(env, "brick")
    place(env, XC, YC)
    pick(env, "roof")
    place(env, XC, YC)
    assert env.abstract_state() == named("_b_,_r_")
    roof = next(q for q in env.poses() if q.kind == "roof")
    assert roof.position[2] == pytest.approx(0.04 + 0.0145, abs=1e-3)


def test_brick_over_the_platform_edge_sets_the_flag(env: BlockEnv) -> None:
    env.reset(G.index("_b_"))
    pick(env, "brick")
    place(env, g.PLATFORM_X[1] - 0.008, YC)  # 7 mm over the edge, centre of mass inside
    reading = env.reading()
    assert reading.state == AbstractState(0, True)
    assert "edge" in reading.reason
    assert env.progress(G.index("_b_")) == 0.0


def test_imprecise_place_makes_the_cube_fall_off(env: BlockEnv) -> None:
    env.reset(G.index("_b_,c__"))
    pick(env, "brick")
    place(env, XC, YC)
    pick(env, "cube")
    place(env, XC + 0.022, YC - D)  # centre 7 mm beyond the brick's side
    cube = next(q for q in env.poses() if q.kind == "cube")
    assert cube.position[2] < 0.04  # it did not stay on the brick
    assert env.abstract_state() != named("_b_,c__")


def test_block_pushed_out_of_the_workspace_is_reported(env: BlockEnv) -> None:
    env.reset(G.index("c_c"))
    index = int(np.argmin([q.position[0] for q in env.poses()]))
    assert not env.left_workspace()
    env.push(index, (-2.0, 0.0, 0.0))
    assert env.poses()[index].position[0] < g.WORKSPACE_X[0]
    assert env.left_workspace()


def test_block_placed_outside_the_workspace_is_reported(env: BlockEnv) -> None:
    env.reset(G.index("c__"))
    pick(env, "cube", dx=-0.025)  # grasped 2.5 cm from its centre
    assert env.held.offset[0] == pytest.approx(0.025, abs=2e-3)
    env.step(89, 45)
    assert env.poses()[0].position[0] > g.WORKSPACE_X[1]
    assert env.left_workspace()


def test_tower_knocked_over_is_not_read_as_built(env: BlockEnv) -> None:
    goal = G.index("_b_,_b_,_b_,_r_")
    assert Oracle(env).run(goal).success
    assert env.abstract_state() == named("_b_,_b_,_b_,_r_")
    top = int(np.argmax([q.position[2] for q in env.poses()]))
    below = int(np.argsort([q.position[2] for q in env.poses()])[-2])
    env.push(below, (1.0, 0.0, 0.0))
    assert env.poses()[top].position[2] < 0.1
    assert env.abstract_state() != named("_b_,_b_,_b_,_r_")
    assert env.progress(goal) < 1.0


def test_pick_takes_the_block_out_and_records_the_in_hand_image(env: BlockEnv) -> None:
    env.reset(G.index("_b_,c__"))
    pick(env, "brick")
    place(env, XC, YC)
    cube = next(q for q in env.poses() if q.kind == "cube")
    px, py = g.world_to_pixel(*cube.position[:2])
    obs = env.step(px, py)
    assert obs.holding
    assert obs.in_hand[12, 12] == pytest.approx(0.03, abs=1e-4)
    assert obs.in_hand[0, 0] == pytest.approx(0.0, abs=1e-4) and obs.in_hand.max() <= 0.03
    assert obs.heightmap[px, py] == 0.0  # the cube is gone from the scene
    assert len(env.poses()) == 1 and not env.left_workspace()
    place(env, XC, YC - D)
    obs = env.step(*g.world_to_pixel(XC, YC - D))  # pick it again from the brick's top
    assert obs.holding
    # relative to the pick surface: the cube's top reads 0.03, the brick top around it 0
    assert obs.in_hand[12, 12] == pytest.approx(0.03, abs=1e-3)
    assert obs.in_hand[12, 12 + 8] == pytest.approx(0.0, abs=1e-3)
    assert env.abstract_state() == named("_b_")
    obs = env.step(*g.world_to_pixel(XC, YC + D))
    assert not obs.holding and not obs.in_hand.any()


def test_pick_that_finds_nothing_is_a_wasted_step(env: BlockEnv) -> None:
    before = env.reset(G.index("_b_"))
    obs = env.step(*g.world_to_pixel(XC, YC))  # the empty platform
    assert not obs.holding and env.held is None
    assert np.array_equal(obs.heightmap, before.heightmap)


def test_same_seed_and_actions_give_the_same_observations() -> None:
    goal = G.index("c_c,_b_,_r_")
    runs = []
    for _ in range(2):
        rng = np.random.default_rng(5)
        with BlockEnv(G, seed=7) as e:
            trace = [e.reset(goal)]
            states = [e.abstract_state()]
            for _ in range(30):
                # random actions near the blocks so that picks and places happen
                q = e.poses()[int(rng.integers(len(e.poses())))]
                target = q.position[:2] if not e.holding else np.array([XC, YC])
                px, py = g.world_to_pixel(*(target + rng.normal(0, 0.01, 2)))
                trace.append(e.step(px, py))
                states.append(e.abstract_state())
            runs.append((trace, states))
    (a, sa), (b, sb) = runs
    assert sa == sb
    assert any(o.holding for o in a)
    for oa, ob in zip(a, b, strict=True):
        assert np.array_equal(oa.heightmap, ob.heightmap)
        assert np.array_equal(oa.in_hand, ob.in_hand) and oa.holding == ob.holding
    with BlockEnv(G, seed=8) as other:
        assert not np.array_equal(other.reset(goal).heightmap, a[0].heightmap)


def test_out_of_range_actions_and_goals_raise_clear_errors(env: BlockEnv) -> None:
    with pytest.raises(RuntimeError, match="before reset"):
        env.step(0, 0)
    env.reset(G.index("_b_"))
    with pytest.raises(ValueError, match=r"px must be an integer pixel in 0\.\.89, got 90"):
        env.step(90, 0)
    with pytest.raises(ValueError, match=r"py must be an integer pixel in 0\.\.89, got -1"):
        env.step(0, -1)
    with pytest.raises(ValueError, match="px must be an integer pixel"):
        env.step(1.5, 0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"goal must be a structure index in 0\.\.155, got 156"):
        env.reset(156)
    with pytest.raises(ValueError, match="block must index"):
        env.push(5, (1.0, 0.0, 0.0))
    env.step(np.int64(3), np.int16(4))  # numpy integers are fine


def test_bodies_are_reused_across_resets(env: BlockEnv) -> None:
    kw = {"physicsClientId": env.scene.client}
    for name in ("c_c,c_c,c_c,c_c,c_c", "_b_,_b_,_b_,_b_,_r_", "_r_", "c_c,c_c,c_c,c_c,c_c"):
        env.reset(G.index(name))
    # ground + platform + 10 cubes + 4 bricks + 1 roof
    assert p.getNumBodies(**kw) == 2 + 10 + 4 + 1
    env.reset(G.index("_r_"))
    assert len(env.poses()) == 1
    assert all(g.in_workspace(*q.position[:2]) for q in env.poses())


def test_side_view_and_rgb_render(env: BlockEnv) -> None:
    env.reset(G.index("_b_"))
    empty = env.side_view()
    pick(env, "brick")
    place(env, XC, YC)
    side = env.side_view()
    assert side.shape == (72, 72) and side.dtype == np.float32
    assert (side < empty).sum() > 100  # the brick stands in front of the far plane
    rgb = env.render_rgb(160, 120)
    assert rgb.shape == (120, 160, 3) and rgb.dtype == np.uint8 and rgb.std() > 10


def test_picking_a_block_from_under_another_lets_the_top_one_fall(env: BlockEnv) -> None:
    env.reset(G.index("c_c"))
    low, high = env.poses()
    assert env.step(*g.world_to_pixel(*high.position[:2])).holding
    place(env, low.position[0] + 0.012, low.position[1])  # on ``low``, 1.2 cm off its centre
    on_top = max(env.poses(), key=lambda q: q.position[2])
    assert on_top.position[2] == pytest.approx(0.045, abs=1e-3)
    bottom = min(env.poses(), key=lambda q: q.position[2])
    obs = env.step(*g.world_to_pixel(bottom.position[0] - 0.025, bottom.position[1]))
    assert obs.holding
    (fallen,) = env.poses()
    assert fallen.position[2] == pytest.approx(0.015, abs=1e-3)
