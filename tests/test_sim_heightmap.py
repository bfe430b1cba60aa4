"""Pixel convention, analytic heightmap and side view, checked against exact values and Bullet."""

from __future__ import annotations

import numpy as np
import pytest

from services.blocks import geometry as g
from services.blocks.heightmap import (
    SIDE_FAR,
    SIDE_PLANE_X,
    SIDE_RES,
    SIDE_TOP,
    SIDE_Y0,
    heightmap_view,
    heights,
    side_view,
    solid,
)
from services.blocks.layout import LayoutError, spawn_layout
from services.blocks.scene import Scene, p


def test_pixel_convention_round_trips() -> None:
    assert g.pixel_to_world(0, 0) == (0.35, -0.15)
    x, y = g.pixel_to_world(30, 60)
    assert (x, y) == (pytest.approx(0.45), pytest.approx(0.05))
    assert g.world_to_pixel(x, y) == (30, 60)
    assert g.world_to_pixel(5.0, -5.0) == (89, 0)


def test_heightmap_of_platform_and_cube_is_exact() -> None:
    view = heightmap_view()
    cube = g.block_pose("cube", 0.45, 0.05)
    hm = heights(view, [solid(cube.kind, cube.position, cube.rotation)])
    assert hm.shape == (90, 90) and hm.dtype == np.float32
    # the cube covers x in [0.435, 0.465] -> px 26..34 (points 0.4367..0.4633)
    assert hm[30, 60] == pytest.approx(0.03) and hm[26, 60] == pytest.approx(0.03)
    assert hm[25, 60] == 0.0 and hm[35, 60] == 0.0
    # the platform: x in [0.555, 0.635] -> px 62..85, y in [-0.135, -0.015] -> py 5..40
    assert hm[62, 5] == pytest.approx(0.01) and hm[85, 40] == pytest.approx(0.01)
    assert hm[61, 5] == 0.0 and hm[62, 41] == 0.0
    assert np.count_nonzero(hm == np.float32(0.01)) == 24 * 36


def test_roof_ridge_and_side_view() -> None:
    roof = g.block_pose("roof", 0.5, 0.0)
    hm = heights(heightmap_view(), [solid(roof.kind, roof.position, roof.rotation)])
    px, py = g.world_to_pixel(0.5, 0.0)
    assert hm[px, py] == pytest.approx(0.029, abs=1e-6)
    # one pixel (3.33 mm) off the ridge the slope has dropped by 2 * 0.029 / 0.03 * RES
    assert hm[px + 1, py] == pytest.approx(0.029 - 2 * 0.029 / 0.03 * g.RES, abs=1e-6)

    cube = g.block_pose("cube", g.PLATFORM_CENTER[0], g.PLATFORM_CENTER[1], g.PLATFORM_TOP + 0.015)
    side = side_view().render([solid(cube.kind, cube.position, cube.rotation)])
    assert side.shape == (72, 72)
    row = int((SIDE_TOP - 0.025) / SIDE_RES)  # a row through the cube's middle
    col = int((g.PLATFORM_CENTER[1] - SIDE_Y0) / SIDE_RES)
    assert side[row, col] == pytest.approx(g.PLATFORM_CENTER[0] - 0.015 - SIDE_PLANE_X)
    assert side[0, col] == SIDE_FAR
    platform_row = int((SIDE_TOP - 0.005) / SIDE_RES)
    assert side[platform_row, col] == pytest.approx(g.PLATFORM_X[0] - SIDE_PLANE_X)


def test_a_side_view_pixel_reads_the_mean_depth_over_its_area() -> None:
    """A cube's left face a quarter into a pixel: one centre ray reads the cube, four rays
    per pixel side read three quarters cube and one quarter far plane."""
    col, row = 30, int((SIDE_TOP - 0.025) / SIDE_RES)  # a row through the cube's middle
    y_left = SIDE_Y0 + (col + 0.25) * SIDE_RES
    cube = g.block_pose("cube", g.PLATFORM_CENTER[0], y_left + 0.015, g.PLATFORM_TOP + 0.015)
    solids = [solid(cube.kind, cube.position, cube.rotation)]
    front = g.PLATFORM_CENTER[0] - 0.015 - SIDE_PLANE_X
    one, four = side_view(1).render(solids), side_view(4).render(solids)
    assert one.shape == four.shape == (72, 72)
    assert one[row, col] == pytest.approx(front)
    assert four[row, col] == pytest.approx(0.75 * front + 0.25 * SIDE_FAR)
    assert four[row, col + 1] == pytest.approx(front) and four[row, col - 1] == SIDE_FAR
    assert np.allclose(one[:, : col - 1], four[:, : col - 1])  # the platform's face is flat
    for bad in (0, 17):
        with pytest.raises(ValueError, match="side_supersample must be an integer in 1..16"):
            side_view(bad)


def test_analytic_heightmap_matches_bullet_ray_casts() -> None:
    """Random tilted blocks: the analytic map agrees with rayTestBatch up to Bullet's margin."""
    scene = Scene()
    kw = {"physicsClientId": scene.client}
    rng = np.random.default_rng(3)
    pixels = np.arange(g.IMAGE_SIZE)
    xs, ys = np.meshgrid(*g.pixel_to_world(pixels, pixels), indexing="ij")
    starts = np.stack([xs.ravel(), ys.ravel(), np.full(xs.size, 1.0)], axis=1)
    ends = starts * np.array([1.0, 1.0, 0.0]) - np.array([0.0, 0.0, 0.01])
    try:
        for kind, body in zip(g.KINDS, scene.acquire(list(g.KINDS)), strict=True):
            pos = [rng.uniform(0.4, 0.5), rng.uniform(0.0, 0.1), 0.08]
            quat = p.getQuaternionFromEuler(rng.uniform(-0.6, 0.6, 3).tolist())
            p.resetBasePositionAndOrientation(body, pos, quat, **kw)
            pose = g.BlockPose(kind, np.array(pos), g.quat_to_matrix(quat))
            hm = heights(heightmap_view(), [solid(kind, pose.position, pose.rotation)])
            rays = p.rayTestBatch(starts.tolist(), ends.tolist(), **kw)
            ray = np.array([r[3][2] if r[0] >= 0 else 0.0 for r in rays]).reshape(90, 90)
            inside = (hm > 0.011) & (ray > 0.011)
            interior = inside.copy()  # away from edges, where Bullet's 1 mm margin shows
            interior[1:-1, 1:-1] &= inside[:-2, 1:-1] & inside[2:, 1:-1]
            interior[1:-1, 1:-1] &= inside[1:-1, :-2] & inside[1:-1, 2:]
            assert interior.sum() > 40, kind
            error = np.abs(hm - ray)[interior]
            assert np.median(error) < 1e-4 and np.quantile(error, 0.9) < 0.0025, kind
            assert error.max() < 0.005, kind
            assert abs(int((hm > 0.011).sum()) - int((ray > 0.011).sum())) < 0.2 * inside.sum()
            scene.park(body)
    finally:
        scene.close()


def test_spawn_layout_keeps_gaps_and_stays_off_the_platform() -> None:
    kinds = ["cube"] * 10
    centres = spawn_layout(kinds, np.random.default_rng(0), 0.02)
    assert centres.shape == (10, 2)
    for i in range(10):
        assert not (
            g.PLATFORM_X[0] - 0.035 < centres[i, 0] < g.PLATFORM_X[1] + 0.035
            and g.PLATFORM_Y[0] - 0.035 < centres[i, 1] < g.PLATFORM_Y[1] + 0.035
        )
        for j in range(i):
            assert np.abs(centres[i] - centres[j]).max() >= 0.03 + 0.02 - 1e-9
    again = spawn_layout(kinds, np.random.default_rng(0), 0.02)
    assert np.array_equal(centres, again)
    with pytest.raises(LayoutError, match="no spawn layout"):
        spawn_layout(["brick"] * 40, np.random.default_rng(0), 0.02)


def test_the_heightmap_range_matches_the_simulated_blocks() -> None:
    """A cube on the platform reaches the top of the height-1 heightmap range."""
    from common.episode import reference_heightmap_max_m

    top = g.block_pose("cube", g.PLATFORM_CENTER[0], g.PLATFORM_CENTER[1], g.PLATFORM_TOP + 0.015)
    assert float(top.bounds[1][2]) == pytest.approx(reference_heightmap_max_m(1))
