"""Side views stored with 16 depth bits: the same scenes as 8-bit data with finer depth, a
format the reader checks, and a classifier that records its data's depth and is fed it the
same way when the agent acts."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.episode import quantize
from common.goal_graph import default_graph
from services.abstraction.classifier import (
    LearnedAbstraction,
    SideViewNet,
    load_classifier,
    save_classifier,
    to_input,
)
from services.abstraction.collect import CollectOptions, Frame, collect
from services.abstraction.dataset import (
    IMAGE_MAX_M,
    MANIFEST,
    DataError,
    depth_bits,
    load_pairs,
)
from services.abstraction.evaluate import evaluate_classifier
from services.abstraction.train import TrainOptions, checkpoint_meta, train_classifier
from services.cli.main import app

GRAPH = default_graph()
OPTIONS = CollectOptions(max_height=2, seed=3, wrong_place_prob=0.3, side_supersample=1)
LEVEL_8, LEVEL_16 = IMAGE_MAX_M / 255, IMAGE_MAX_M / 65535


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def _collect(folder: Path, bits: int, pairs: int = 40) -> list[Frame]:
    frames: list[Frame] = []
    options = CollectOptions(**{**OPTIONS.__dict__, "depth_bits": bits})
    collect(folder, GRAPH, pairs, options, on_pair=lambda frame, _: frames.append(frame))
    return frames


def _collect_folder(folder: Path, bits: int) -> Path:
    _collect(folder, bits)
    return folder


def test_quantize_at_16_bits_is_within_half_a_level_and_8_bits_is_unchanged() -> None:
    depth = np.random.default_rng(0).uniform(-0.01, 0.13, (64, 72, 72)).astype(np.float32)
    fine = quantize(depth, IMAGE_MAX_M, np.uint16)
    assert fine.dtype == np.uint16 and fine.min() == 0 and fine.max() == 65535
    inside = (depth >= 0) & (depth <= IMAGE_MAX_M)
    error = np.abs(fine.astype(np.float64) * LEVEL_16 - depth)[inside]
    assert error.max() <= 0.5 * LEVEL_16 * 1.01
    old = np.rint(np.clip(depth / IMAGE_MAX_M, 0.0, 1.0) * 255.0).astype(np.uint8)
    assert np.array_equal(quantize(depth, IMAGE_MAX_M), old)


def test_16_bit_data_holds_the_same_pairs_as_8_bit_data_with_finer_depth(tmp_path: Path):
    frames = _collect(tmp_path / "d16", 16)
    coarse, m8, _ = load_pairs(_collect_folder(tmp_path / "d8", 8))
    fine, m16, _ = load_pairs(tmp_path / "d16")
    assert m8["image"]["dtype"] == "uint8" and m16["image"]["dtype"] == "uint16"
    assert (depth_bits(m8), depth_bits(m16)) == (8, 16)
    assert fine.images.dtype == np.uint16
    for name in ("structures", "flags", "scenes", "margins"):
        assert np.array_equal(getattr(fine, name), getattr(coarse, name))
    as_metres = fine.images.astype(np.float64) * LEVEL_16
    assert np.abs(as_metres - coarse.images * LEVEL_8).max() <= 0.5 * LEVEL_8 + LEVEL_16
    truth = np.stack([f.image for f in frames]).astype(np.float64)
    assert np.abs(as_metres - truth).max() <= 0.5 * LEVEL_16 * 1.01
    assert np.abs(coarse.images * LEVEL_8 - truth).max() > 0.3 * LEVEL_8  # 8 bits lose depth
    assert len(np.unique(fine.images)) > 3 * len(np.unique(coarse.images))


def test_a_manifest_or_chunk_of_another_depth_is_refused(tmp_path: Path) -> None:
    folder = _collect_folder(tmp_path / "d", 16)
    good = json.loads((folder / MANIFEST).read_text())
    edits = {
        "the image dtype without its setting": ({"depth_bits": 8}, "image .*uint16"),
        "no setting": ({"depth_bits": None}, "depth_bits must be 8 or 16, got None"),
        "a bit count not stored": ({"depth_bits": 12}, "depth_bits must be 8 or 16, got 12"),
        "a bool": ({"depth_bits": True}, "got True"),
    }
    for edit, match in edits.values():
        (folder / MANIFEST).write_text(json.dumps({**good, **edit}))
        with pytest.raises(DataError, match=match):
            load_pairs(folder)
    (folder / MANIFEST).write_text(json.dumps(good))
    chunk = folder / good["chunks"][0]["file"]
    with np.load(chunk) as npz:
        arrays = {name: npz[name] for name in npz.files}
    np.savez_compressed(chunk, **{**arrays, "images": (arrays["images"] >> 8).astype(np.uint8)})
    with pytest.raises(DataError, match="images is uint8 .* expected uint16"):
        load_pairs(folder)
    with pytest.raises(ValueError, match="depth_bits must be 8 or 16, got 32"):
        CollectOptions(depth_bits=32)


def test_a_16_bit_classifier_records_its_depth_and_is_fed_16_bit_depth_when_acting(
    tmp_path: Path,
) -> None:
    frames = _collect(tmp_path / "d16", 16, pairs=60)
    pairs, manifest, graph = load_pairs(tmp_path / "d16")
    options = TrainOptions(epochs=1, batch_size=16, width=4, held_out=0.2)
    model, history = train_classifier(pairs, graph, options, torch.device("cpu"))
    save_classifier(tmp_path / "c.pt", model, checkpoint_meta(manifest, options, history))
    net, meta = load_classifier(tmp_path / "c.pt", torch.device("cpu"), len(graph))
    assert meta["depth_bits"] == 16
    seen: list[torch.Tensor] = []
    net.register_forward_pre_hook(lambda _, inputs: seen.append(inputs[0]))
    acting = LearnedAbstraction(net, torch.device("cpu"), 1, depth_bits(meta))
    acting.predict(np.stack([f.image for f in frames]))
    assert torch.equal(seen[0], to_input(torch.from_numpy(pairs.images)))
    coarse_data = _collect_folder(tmp_path / "d8", 8)
    coarse, coarse_manifest, _ = load_pairs(coarse_data)
    with pytest.raises(ValueError, match="trained on side views of 16 depth bits, the data has 8"):
        evaluate_classifier(net, graph, coarse, coarse_manifest, meta, torch.device("cpu"))
    report = evaluate_classifier(net, graph, pairs, manifest, meta, torch.device("cpu"))
    assert report["split"] == "held-out"
    assert report["accuracy"] == pytest.approx(history[-1].held_out_accuracy)


def test_to_input_scales_either_depth_to_0_1_and_refuses_others() -> None:
    top8 = torch.full((1, 72, 72), 255, dtype=torch.uint8)
    top16 = torch.full((1, 72, 72), 65535, dtype=torch.uint16)
    assert torch.equal(to_input(top8), torch.ones(1, 1, 72, 72))
    assert torch.equal(to_input(top16), torch.ones(1, 1, 72, 72))
    with pytest.raises(ValueError, match="uint8 or uint16 .* got torch.int16"):
        to_input(torch.zeros(1, 72, 72, dtype=torch.int16))


def test_an_older_checkpoint_reads_8_bit_depth_and_a_bad_depth_is_refused(tmp_path: Path):
    model = SideViewNet(len(GRAPH), width=4)
    save_classifier(tmp_path / "old.pt", model, {"side_supersample": 4})
    assert depth_bits(load_classifier(tmp_path / "old.pt", torch.device("cpu"))[1]) == 8
    save_classifier(tmp_path / "bad.pt", model, {"depth_bits": 10})
    with pytest.raises(ValueError, match="bad.pt: depth_bits must be 8 or 16, got 10"):
        load_classifier(tmp_path / "bad.pt", torch.device("cpu"))


def test_collect_refuses_a_depth_it_cannot_store_before_any_work(tmp_path: Path) -> None:
    args = ["abstraction", "collect", "--out", str(tmp_path / "d"), "--pairs", "4"]
    result = CliRunner().invoke(app, [*args, "--depth-bits", "12"])
    assert result.exit_code == 2 and "depth_bits must be 8 or 16, got 12" in result.output
    assert not (tmp_path / "d").exists()
