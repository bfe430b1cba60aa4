"""Side views are stored with 8 depth bits only: data and classifiers from the retired
16-bit option (``collect --depth-bits 16``) are refused by name, not misread."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from common.goal_graph import default_graph
from services.abstraction.classifier import (
    SideViewNet,
    load_classifier,
    save_classifier,
    to_input,
)
from services.abstraction.collect import CollectOptions, collect
from services.abstraction.dataset import MANIFEST, DataError, load_pairs

GRAPH = default_graph()
RETIRED = r"depth_bits 16: only 8-bit depth is read \(16 bits is retired\)"


def test_a_data_folder_of_16_bit_depth_is_refused_by_name(tmp_path: Path) -> None:
    folder = tmp_path / "d"
    collect(folder, GRAPH, 10, CollectOptions(max_height=1, seed=3, side_supersample=1))
    good = json.loads((folder / MANIFEST).read_text())
    assert "depth_bits" not in good and good["image"]["dtype"] == "uint8"
    (folder / MANIFEST).write_text(json.dumps({**good, "depth_bits": 8}))  # before retirement
    assert len(load_pairs(folder)[0]) == 10
    image16 = {**good["image"], "dtype": "uint16"}
    (folder / MANIFEST).write_text(json.dumps({**good, "depth_bits": 16, "image": image16}))
    with pytest.raises(DataError, match=f"{MANIFEST}: {RETIRED}$"):
        load_pairs(folder)
    for bits in (None, True, 12):
        (folder / MANIFEST).write_text(json.dumps({**good, "depth_bits": bits}))
        with pytest.raises(DataError, match=f"depth_bits {bits!r}: only 8-bit depth is read"):
            load_pairs(folder)


def test_a_classifier_trained_on_16_bit_data_is_refused_by_name(tmp_path: Path) -> None:
    model = SideViewNet(len(GRAPH), width=4)
    for name, meta in (("old", {}), ("eight", {"depth_bits": 8})):
        save_classifier(tmp_path / f"{name}.pt", model, meta)
        load_classifier(tmp_path / f"{name}.pt", torch.device("cpu"))
    save_classifier(tmp_path / "fine.pt", model, {"depth_bits": 16})
    with pytest.raises(ValueError, match=f"fine.pt: {RETIRED}$"):
        load_classifier(tmp_path / "fine.pt", torch.device("cpu"))


def test_to_input_scales_8_bit_depth_to_0_1_and_refuses_others() -> None:
    top = torch.full((1, 72, 72), 255, dtype=torch.uint8)
    assert torch.equal(to_input(top), torch.ones(1, 1, 72, 72))
    for dtype in (torch.uint16, torch.int16):
        with pytest.raises(ValueError, match=f"images must be uint8 .* got {dtype}"):
            to_input(torch.zeros(1, 72, 72, dtype=dtype))
