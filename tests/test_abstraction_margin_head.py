"""The classifier's auxiliary margin head: its target, the loss it adds, its checkpoint, the
data it needs, and that it learns how far a reading sits from a rule's boundary."""

from __future__ import annotations

import json
import math
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.augment import augment
from common.goal_graph import default_graph
from services.abstraction.classifier import (
    MARGIN_CLIP_M,
    SideViewNet,
    load_classifier,
    loss_fn,
    margin_target,
    predict,
    predict_all,
    save_classifier,
)
from services.abstraction.collect import CollectOptions, collect
from services.abstraction.dataset import MANIFEST, Pairs, load_pairs
from services.abstraction.evaluate import evaluate_classifier, margin_head_report
from services.abstraction.train import (
    TrainOptions,
    checkpoint_meta,
    scene_split,
    train_classifier,
)
from services.cli.main import app
from tests.classifier_files import round_trip

GRAPH = default_graph()


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_the_target_is_the_margin_in_centimetres_clipped_at_one() -> None:
    margins = torch.tensor([0.0, 0.00042, 0.0075, 0.01, 0.2, math.inf])
    assert margin_target(margins).tolist() == pytest.approx([0.0, 0.042, 0.75, 1.0, 1.0, 1.0])


def test_the_margin_head_adds_its_l1_error_to_the_loss() -> None:
    torch.manual_seed(0)
    model = SideViewNet(len(GRAPH), width=4, layer_head=(5, 6), margin_head=True)
    s, f, layers, margins = model(torch.rand(8, 1, 72, 72))
    s8, f8 = s, f
    assert margins.shape == (8,) and layers.shape == (8, 5, 6)
    structures, flags = torch.randint(0, 156, (8,)), torch.randint(0, 2, (8,))
    targets = torch.from_numpy(GRAPH.layer_table)[structures]
    truth = torch.tensor([0.0, 0.001, 0.002, 0.004, 0.008, 0.016, 0.5, math.inf])
    with_layers = loss_fn((s, f, layers), structures, flags, targets)
    l1 = (margins - margin_target(truth)).abs().mean()
    got = loss_fn((s, f, layers, margins), structures, flags, targets, truth)
    assert torch.allclose(got, with_layers + l1)
    only = SideViewNet(len(GRAPH), width=4, margin_head=True)
    s, f, margins = only(torch.rand(3, 1, 72, 72))
    assert torch.allclose(
        loss_fn((s, f, margins), structures[:3], flags[:3], margins_m=truth[:3]),
        loss_fn((s, f), structures[:3], flags[:3])
        + (margins - margin_target(truth[:3])).abs().mean(),
    )
    with pytest.raises(ValueError, match="1 auxiliary outputs for 0 targets.*margin targets"):
        loss_fn((s, f, margins), structures[:3], flags[:3])
    with pytest.raises(ValueError, match="layer logits must be \\(B, H, K\\), got \\(3,\\)"):
        loss_fn((s, f, margins), structures[:3], flags[:3], targets[:3])
    with pytest.raises(ValueError, match="margins \\(8, 5, 6\\) for targets \\(8,\\)"):
        loss_fn((s8, f8, layers), structures, flags, margins_m=truth)
    # the structure and flag heads predict as a network without the head does
    stored = torch.randint(0, 256, (3, 72, 72), dtype=torch.uint8)
    plain = SideViewNet(len(GRAPH), width=4)
    plain.load_state_dict({k: v for k, v in only.state_dict().items() if "margins" not in k})
    pairs = zip(predict(only, stored), predict(plain, stored), strict=True)
    assert all(np.array_equal(a, b) for a, b in pairs)


def test_a_margin_head_checkpoint_round_trips_and_a_bad_one_is_refused(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = SideViewNet(len(GRAPH), width=4, margin_head=True)
    back, payload = round_trip(model, tmp_path / "m.pt")
    assert back.margin_head
    torch.save({**payload, "margin_head": "no"}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="bad.pt: margin_head must be a bool, got 'no'"):
        load_classifier(tmp_path / "bad.pt", torch.device("cpu"))
    old = {k: v for k, v in payload.items() if k != "margin_head"}
    old["weights"] = {k: v for k, v in payload["weights"].items() if "margins" not in k}
    torch.save(old, tmp_path / "old.pt")  # from before the option: no margin head
    assert not load_classifier(tmp_path / "old.pt", torch.device("cpu"))[0].margin_head


def test_the_margin_head_learns_how_far_a_reading_is_from_a_boundary(tmp_path: Path) -> None:
    options = CollectOptions(max_height=1, seed=6, side_supersample=1)
    collect(tmp_path / "d", GRAPH, 400, options)
    pairs, _, graph = load_pairs(tmp_path / "d")
    train = TrainOptions(
        epochs=10, batch_size=16, width=8, augment=False, lr_schedule="constant", margin_head=True
    )
    rows = scene_split(pairs.scenes, train)[0]
    images = torch.from_numpy(pairs.images[rows])
    truth = pairs.margins[rows].clip(max=MARGIN_CLIP_M)
    torch.manual_seed(train.seed)  # the network training starts from
    untrained = predict_all(SideViewNet(len(graph), 8, margin_head=True), images).margins
    model, _ = train_classifier(pairs, graph, train, torch.device("cpu"))
    got = predict_all(model, images).margins
    assert abs(np.corrcoef(untrained, truth)[0, 1]) < 0.3
    assert np.corrcoef(got, truth)[0, 1] > 0.5  # 0.6 here
    assert np.abs(got - truth).mean() < 0.5 * np.abs(untrained - truth).mean()


def test_train_refuses_a_margin_head_on_data_without_margins(tmp_path: Path) -> None:
    collect(tmp_path / "d", GRAPH, 40, CollectOptions(max_height=1, seed=4, side_supersample=1))
    manifest = json.loads((tmp_path / "d" / MANIFEST).read_text())
    for chunk in manifest["chunks"]:  # rewrite as format 1: no margins, no rules
        path = tmp_path / "d" / chunk["file"]
        with np.load(path) as npz:
            kept = {n: npz[n] for n in ("images", "structures", "flags", "scenes")}
        np.savez_compressed(path, **kept)
    (tmp_path / "d" / MANIFEST).write_text(json.dumps({**manifest, "format": 1}))
    args = ["abstraction", "train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "c.pt")]
    args += ["--epochs", "1", "--width", "4", "--held-out", "0.3", "--device", "cpu"]
    result = CliRunner().invoke(app, [*args, "--margin-head"])
    assert result.exit_code == 2
    assert "a margin head needs data with margins (format 2 or later)" in result.output
    assert not (tmp_path / "c.pt").exists()
    assert CliRunner().invoke(app, args).exit_code == 0  # without the head it trains


def test_margin_head_report_gives_the_mean_error_per_bin_below_the_clip() -> None:
    truth_mm = np.array([0.2, 0.4, 0.7, 1.5, 3.0, 7.0, 12.0, math.inf, np.nan])
    predicted_mm = np.array([0.5, 0.1, 1.7, 1.5, 5.0, 10.0, 10.0, 9.0, 1.0])
    pairs = Pairs(
        np.zeros((9, 72, 72), np.uint8),
        np.zeros(9, np.int16),
        np.zeros(9, np.bool_),
        np.arange(9, dtype=np.int32),
        (truth_mm / 1000).astype(np.float32),
        np.zeros(9, np.int8),
    )
    report = margin_head_report((predicted_mm / 1000).astype(np.float32), pairs)
    assert report["within_clip"] == {"pairs": 6, "error_mm": pytest.approx(6.6 / 6, abs=1e-3)}
    assert report["per_margin"] == {
        "0-0.5 mm": {"pairs": 2, "error_mm": pytest.approx(0.3, abs=1e-3)},
        "0.5-1 mm": {"pairs": 1, "error_mm": pytest.approx(1.0, abs=1e-3)},
        "1-2 mm": {"pairs": 1, "error_mm": pytest.approx(0.0, abs=1e-3)},
        "2-5 mm": {"pairs": 1, "error_mm": pytest.approx(2.0, abs=1e-3)},
        "5-10 mm": {"pairs": 1, "error_mm": pytest.approx(3.0, abs=1e-3)},
    }


def test_eval_reports_the_margin_head_clean_and_with_noise(tmp_path: Path) -> None:
    collect(tmp_path / "d", GRAPH, 60, CollectOptions(max_height=1, seed=3, side_supersample=1))
    pairs, manifest, graph = load_pairs(tmp_path / "d")
    options = TrainOptions(epochs=1, width=4, held_out=0.3, margin_head=True)
    model, history = train_classifier(pairs, graph, options, torch.device("cpu"))
    meta = checkpoint_meta(manifest, options, history)
    held = pairs.take(scene_split(pairs.scenes, options)[1])
    for noise in (False, True):
        report = evaluate_classifier(
            model, graph, pairs, manifest, meta, torch.device("cpu"), noise, seed=2
        )
        generator = torch.Generator().manual_seed(2)
        transform = partial(augment, generator=generator) if noise else None
        expected = predict_all(model, torch.from_numpy(held.images), transform).margins
        assert report["margin_head"] == margin_head_report(expected, held)
        assert report["margin_head"]["within_clip"]["pairs"] == int(
            (held.margins < MARGIN_CLIP_M).sum()
        )
    save_classifier(tmp_path / "c.pt", model, meta)
    args = ["abstraction", "eval", "--data", str(tmp_path / "d"), "--ckpt", str(tmp_path / "c.pt")]
    printed = CliRunner().invoke(app, [*args, "--device", "cpu"])
    assert printed.exit_code == 0, printed.output
    within = report["margin_head"]["within_clip"]  # the noisy report's pairs are the same
    assert f"over the {within['pairs']} pairs within 10 mm of a boundary" in printed.output
    saved = json.loads((tmp_path / "c-eval.json").read_text())["margin_head"]
    assert saved["within_clip"]["pairs"] == within["pairs"] and "beyond_clip" in saved
    plain = SideViewNet(len(GRAPH), width=4)
    assert "margin_head" not in evaluate_classifier(
        plain, graph, pairs, manifest, meta, torch.device("cpu")
    )
    assert predict_all(plain, torch.from_numpy(held.images)).margins is None
