"""The cross view: the side view turned a right angle, recorded beside it, read by a
classifier as a second channel, checked wherever the side view's settings are, and rendered
when the agent acts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.augment import augment
from common.goal_graph import default_graph
from services.abstraction.classifier import (
    LearnedAbstraction,
    SideViewNet,
    load_classifier,
    save_classifier,
    to_input,
)
from services.abstraction.collect import CollectOptions, Frame, collect
from services.abstraction.compare import Entrant, compare_classifiers
from services.abstraction.dataset import IMAGE_MAX_M, MANIFEST, DataError, image_views, load_pairs
from services.abstraction.evaluate import evaluate_classifier
from services.abstraction.learned_env import LearnedAbstractionEnv
from services.abstraction.train import TrainOptions, checkpoint_meta, train_classifier
from services.blocks import geometry as g
from services.blocks.env import BlockEnv
from services.blocks.heightmap import (
    CROSS_PLANE_Y,
    CROSS_X0,
    SIDE_FAR,
    SIDE_PLANE_X,
    SIDE_RES,
    cross_view,
    side_view,
    solid,
)
from services.cli.main import app

GRAPH = default_graph()
OPTIONS = CollectOptions(max_height=2, seed=3, wrong_place_prob=0.3, side_supersample=1)
CPU = torch.device("cpu")


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _cube_views(dx: float) -> tuple[np.ndarray, np.ndarray]:
    """(side, cross) views of a cube on the platform's centre moved ``dx`` along x."""
    centre = np.array([g.PLATFORM_CENTER[0] + dx, g.PLATFORM_CENTER[1], g.PLATFORM_TOP + 0.015])
    cube = [solid("cube", centre, np.eye(3))]
    return side_view(4).render(cube), cross_view(4).render(cube)


def test_the_cross_view_sees_across_what_the_side_view_sees_as_depth() -> None:
    rows = slice(57, 63)  # wholly within the cube's height, above the platform
    side0, cross0 = _cube_views(0.0)
    side4, cross4 = _cube_views(0.004)
    near_y = g.PLATFORM_CENTER[1] - 0.015
    inside = cross0[rows][:, 33:42]
    assert np.allclose(inside, near_y - CROSS_PLANE_Y)
    # the side view: the same pixels covered, every one 4 mm deeper
    covered = side0[rows] < SIDE_FAR
    assert np.array_equal(covered, side4[rows] < SIDE_FAR)
    near_x = g.PLATFORM_CENTER[0] - 0.015
    assert np.allclose(side0[rows][covered], near_x - SIDE_PLANE_X)
    assert np.allclose(side4[rows][covered] - side0[rows][covered], 0.004)

    def coverage(view: np.ndarray) -> np.ndarray:
        """Each column's covered share of the cube's rows."""
        return ((SIDE_FAR - view[rows]) / (SIDE_FAR - (near_y - CROSS_PLANE_Y))).mean(axis=0)

    # the cross view: the cube's 3 cm across, its centre moved by 4 mm = 1.6 pixels (to
    # within half the spacing of the 4 x 4 rays a pixel)
    for cross, dx in ((cross0, 0.0), (cross4, 0.004)):
        share = coverage(cross)
        assert share.sum() == pytest.approx(0.03 / SIDE_RES, abs=0.25)
        centre_px = (share * (np.arange(72) + 0.5)).sum() / share.sum()
        centre_m = centre_px * SIDE_RES + CROSS_X0
        assert centre_m == pytest.approx(g.PLATFORM_CENTER[0] + dx, abs=SIDE_RES / 8)


def _collect(folder: Path, cross: bool, pairs: int = 40) -> list[Frame]:
    frames: list[Frame] = []
    options = CollectOptions(**{**OPTIONS.__dict__, "cross_view": cross})
    collect(folder, GRAPH, pairs, options, on_pair=lambda frame, _: frames.append(frame))
    return frames


def test_cross_view_data_hold_the_same_pairs_with_the_cross_view_beside(tmp_path: Path) -> None:
    frames = _collect(tmp_path / "two", True)
    _collect(tmp_path / "one", False)
    one, m1, _ = load_pairs(tmp_path / "one")
    two, m2, _ = load_pairs(tmp_path / "two")
    assert (image_views(m1), image_views(m2)) == (1, 2)
    assert m2["image"]["views"] == 2 and "views" not in m1["image"]
    assert one.images.shape == (40, 72, 72) and two.images.shape == (40, 2, 72, 72)
    assert (one.views, two.views) == (1, 2)
    assert np.array_equal(two.images[:, 0], one.images)
    for name in ("structures", "flags", "scenes", "margins", "rules"):
        assert np.array_equal(getattr(two, name), getattr(one, name))
    assert not np.array_equal(two.images[:, 1], two.images[:, 0])
    assert frames[0].image.shape == (2, 72, 72)
    # a manifest that says one view for two-view chunks, or the reverse, is refused
    good = json.loads((tmp_path / "two" / MANIFEST).read_text())
    (tmp_path / "two" / MANIFEST).write_text(json.dumps({**good, "cross_view": False}))
    with pytest.raises(DataError, match="image .*'views': 2"):
        load_pairs(tmp_path / "two")
    image = {k: v for k, v in good["image"].items() if k != "views"}
    one_view = {**good, "cross_view": False, "image": image}
    (tmp_path / "two" / MANIFEST).write_text(json.dumps(one_view))
    shapes = "images is uint8 \\(40, 2, 72, 72\\), expected uint8 \\(40, 72, 72\\)"
    with pytest.raises(DataError, match=shapes):
        load_pairs(tmp_path / "two")
    (tmp_path / "two" / MANIFEST).write_text(json.dumps({**good, "cross_view": "yes"}))
    with pytest.raises(DataError, match="cross_view must be a bool, got 'yes'"):
        load_pairs(tmp_path / "two")


def test_augmentation_gives_each_view_its_own_noise_and_keeps_one_view_as_before() -> None:
    base = torch.rand(3, 1, 72, 72, generator=torch.Generator().manual_seed(0))
    two = torch.cat((base, base), dim=1)
    out = augment(two, torch.Generator().manual_seed(1))
    assert out.shape == two.shape
    assert not torch.allclose(out[:, 0], out[:, 1])  # the same image, other noise
    other = torch.cat((base, torch.zeros_like(base)), dim=1)
    assert torch.equal(augment(other, torch.Generator().manual_seed(1))[:, 0], out[:, 0])
    stacked = augment(two.reshape(6, 1, 72, 72), torch.Generator().manual_seed(1))
    assert torch.equal(stacked.reshape(3, 2, 72, 72), out)


def test_a_two_view_classifier_records_its_views_and_reads_both_when_acting(
    tmp_path: Path,
) -> None:
    _collect(tmp_path / "two", True, pairs=60)
    pairs, manifest, graph = load_pairs(tmp_path / "two")
    options = TrainOptions(epochs=1, batch_size=16, width=4, held_out=0.2)
    model, history = train_classifier(pairs, graph, options, CPU)
    assert model.views == 2 and model.trunk[0].in_channels == 2
    save_classifier(tmp_path / "c.pt", model, checkpoint_meta(manifest, options, history))
    net, meta = load_classifier(tmp_path / "c.pt", CPU, len(graph))
    assert (net.views, meta["cross_view"]) == (2, True)
    report = evaluate_classifier(net, graph, pairs, manifest, meta, CPU)
    assert report["accuracy"] == pytest.approx(history[-1].held_out_accuracy)
    _collect(tmp_path / "one", False)
    one, one_manifest, _ = load_pairs(tmp_path / "one")
    refused = "reads the side and cross views, the data has no cross view"
    with pytest.raises(ValueError, match=refused):
        evaluate_classifier(net, graph, one, one_manifest, meta, CPU)
    with pytest.raises(ValueError, match="reads \\(N, 2, H, W\\) images, got \\(2, 1, 72, 72\\)"):
        net(to_input(torch.from_numpy(one.images[:2])))
    # acting renders both views, quantised as the data were
    seen: list[torch.Tensor] = []
    net.register_forward_pre_hook(lambda _, inputs: seen.append(inputs[0]))
    classifier = LearnedAbstraction(net, CPU, 1)
    assert classifier.cross_view
    env = LearnedAbstractionEnv(BlockEnv(graph, seed=3), classifier)
    try:
        env.reset(graph.goals(2)[0])
        env.abstract_state()
        both = env.env.side_views(1, True)
    finally:
        env.close()
    assert seen[0].shape == (1, 2, 72, 72)
    as_input = torch.from_numpy(both / IMAGE_MAX_M).float().clamp(0, 1)
    assert torch.allclose(seen[0][0], as_input, atol=0.51 / 255)


def test_mismatched_checkpoints_are_refused(tmp_path: Path) -> None:
    model = SideViewNet(len(GRAPH), width=4, views=2)
    save_classifier(tmp_path / "c.pt", model, {"cross_view": False})
    with pytest.raises(ValueError, match="c.pt: the net reads 2 view\\(s\\), its data had 1"):
        load_classifier(tmp_path / "c.pt", CPU)
    for views in (3, True, 2.0):
        with pytest.raises(ValueError, match=f"views must be 1 or 2, got {views!r}"):
            SideViewNet(len(GRAPH), width=4, views=views)
    with pytest.raises(ValueError, match="late_fusion must be a bool, got 1"):
        SideViewNet(len(GRAPH), width=4, views=2, late_fusion=1)
    old = SideViewNet(len(GRAPH), width=4)
    save_classifier(tmp_path / "old.pt", old, {})
    assert load_classifier(tmp_path / "old.pt", CPU)[0].views == 1


def test_collect_and_train_cross_view_from_the_command_line(tmp_path: Path) -> None:
    out = tmp_path / "d"
    args = ["abstraction", "collect", "--out", str(out), "--pairs", "12", "--seed", "2"]
    result = CliRunner().invoke(app, [*args, "--max-height", "2", "--cross-view"])
    assert result.exit_code == 0, result.output
    pairs, manifest, _ = load_pairs(out)
    assert manifest["cross_view"] is True and pairs.images.shape == (12, 2, 72, 72)
    # Cross-view data train with late fusion unless told otherwise; one view cannot.
    _collect(tmp_path / "one", False, pairs=12)
    for data, flag, late in [
        (out, [], True),
        (out, ["--early-fusion"], False),
        (tmp_path / "one", [], False),
    ]:
        ckpt = tmp_path / f"c-{data.name}-{len(flag)}.pt"
        args = ["abstraction", "train", "--data", str(data), "--out", str(ckpt), "--epochs", "1"]
        result = CliRunner().invoke(app, [*args, "--width", "4", "--device", "cpu", *flag])
        assert result.exit_code == 0, result.output
        net, meta = load_classifier(ckpt, CPU)
        assert net.late_fusion is late and meta["options"]["late_fusion"] is late


def test_a_one_view_classifier_reads_the_side_view_of_cross_view_data(tmp_path: Path) -> None:
    _collect(tmp_path / "one", False, pairs=60)
    _collect(tmp_path / "two", True, pairs=60)
    one, one_manifest, graph = load_pairs(tmp_path / "one")
    two, two_manifest, _ = load_pairs(tmp_path / "two")
    options = TrainOptions(epochs=1, batch_size=16, width=4, held_out=0.2)
    side, history = train_classifier(one, graph, options, CPU)
    meta = checkpoint_meta(one_manifest, options, history)
    both, both_history = train_classifier(two, graph, options, CPU)
    both_meta = checkpoint_meta(two_manifest, options, both_history)
    on_one = evaluate_classifier(side, graph, one, one_manifest, meta, CPU)
    on_two = evaluate_classifier(side, graph, two, two_manifest, meta, CPU)
    assert on_two["split"] == on_one["split"] == "held-out"  # the same collection, scenes
    assert on_two == on_one
    entrants = [Entrant("both", both, both_meta), Entrant("side", side, meta)]
    report = compare_classifiers(entrants, graph, two, two_manifest, CPU)
    assert report["pairs"] == on_one["pairs"]
    assert report["classifiers"]["side"]["accuracy"] == on_one["accuracy"]
    assert report["classifiers"]["side"]["per_rule"] == on_one["per_rule"]
    assert report["classifiers"]["both"]["accuracy"] == pytest.approx(
        both_history[-1].held_out_accuracy, abs=5e-5
    )


def test_late_fusion_reads_each_view_through_the_same_convolutions(tmp_path: Path) -> None:
    torch.manual_seed(0)
    net = SideViewNet(len(GRAPH), width=4, views=2, late_fusion=True).eval()
    assert net.trunk[0].in_channels == 1  # a view's depth
    joined: list[torch.Tensor] = []  # the maps the hidden layer reads
    net.trunk[net._convs].register_forward_pre_hook(lambda _, inputs: joined.append(inputs[0]))
    images = torch.rand(3, 2, 72, 72)
    with torch.no_grad():
        net(images)
        net(images.flip(1))  # the views swapped
    first, second = (m.reshape(3, 2, -1, 9, 9) for m in joined)
    # each view's maps are its own, made by the same convolutions in either place
    assert torch.allclose(first[:, 0], second[:, 1]) and torch.allclose(first[:, 1], second[:, 0])
    assert not torch.allclose(first[:, 0], first[:, 1])
    save_classifier(tmp_path / "late.pt", net, {"cross_view": True})
    loaded, _ = load_classifier(tmp_path / "late.pt", CPU)
    assert loaded.late_fusion
    with torch.no_grad():
        assert torch.allclose(loaded(images)[0], net(images)[0])
    with pytest.raises(ValueError, match="late_fusion needs two views"):
        SideViewNet(len(GRAPH), width=4, late_fusion=True)
    _collect(tmp_path / "one", False)
    one, _, graph = load_pairs(tmp_path / "one")
    with pytest.raises(ValueError, match="late fusion joins two views: it needs data with"):
        train_classifier(one, graph, TrainOptions(epochs=1, late_fusion=True), CPU)
