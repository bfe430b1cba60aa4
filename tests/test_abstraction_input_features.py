"""The classifier's extra input channels, Fourier features of the depth and pixel coordinates:
what the first conv sees, the checkpoints, the refusals, and training from the command line."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.goal_graph import default_graph
from services.abstraction.classifier import (
    SideViewNet,
    depth_periods,
    load_classifier,
    predict,
    save_classifier,
)
from services.abstraction.collect import CollectOptions, collect
from services.abstraction.dataset import IMAGE_MAX_M
from services.abstraction.train import TrainOptions
from services.cli.main import app
from tests.classifier_files import round_trip

GRAPH = default_graph()


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_the_periods_halve_from_48_mm_and_a_bad_count_is_refused() -> None:
    assert depth_periods(0) == []
    assert depth_periods(4) == pytest.approx([0.048, 0.024, 0.012, 0.006])
    assert depth_periods(8)[-1] == pytest.approx(0.375e-3)
    for bad in (-1, 9):
        with pytest.raises(ValueError, match=f"depth_octaves must be an int in 0..8, got {bad}"):
            SideViewNet(len(GRAPH), width=4, depth_octaves=bad)
        with pytest.raises(ValueError, match=f"depth_octaves must be an int in 0..8, got {bad}"):
            TrainOptions(depth_octaves=bad)


def test_the_first_conv_sees_the_depth_then_the_sines_then_the_cosines() -> None:
    model = SideViewNet(len(GRAPH), width=4, depth_octaves=3)
    first = model.trunk[0]
    assert isinstance(first, torch.nn.Conv2d) and first.in_channels == 7
    seen: list[torch.Tensor] = []
    first.register_forward_hook(lambda _m, inputs, _out: seen.append(inputs[0]))
    depths_m = torch.tensor([0.0, 0.0031, 0.05, 0.119])  # one constant image per depth
    x = (depths_m / IMAGE_MAX_M).view(-1, 1, 1, 1).expand(-1, 1, 72, 72)
    model(x)
    (features,) = seen
    assert features.shape == (4, 7, 72, 72)
    assert torch.equal(features[:, 0], x[:, 0])
    for k, period in enumerate((0.048, 0.024, 0.012)):
        phase = 2 * math.pi * depths_m.double() / period
        expected = torch.stack((phase.sin(), phase.cos())).float()
        got = features[:, [1 + k, 4 + k]].amax((2, 3)).T
        assert torch.allclose(got, expected, atol=1e-5)
    # a millimetre of depth turns the finest phase by a twelfth of a turn, not 1/120 of the range
    mm = (torch.tensor([0.050, 0.051]) / IMAGE_MAX_M).view(-1, 1, 1, 1).expand(-1, 1, 72, 72)
    seen.clear()
    model(mm)
    finest = seen[0][:, [3, 6], 0, 0]  # sin and cos at 12 mm
    chord = torch.linalg.vector_norm(finest[1] - finest[0]).item()
    assert chord == pytest.approx(2 * math.sin(math.pi / 12), abs=1e-5)  # 0.52
    assert (mm[1] - mm[0]).abs().amax().item() == pytest.approx(1 / 120, abs=1e-6)


def test_coordinates_follow_the_depth_features_as_column_then_row() -> None:
    model = SideViewNet(len(GRAPH), width=4, depth_octaves=2, coordinates=True)
    first = model.trunk[0]
    assert isinstance(first, torch.nn.Conv2d) and first.in_channels == 7
    seen: list[torch.Tensor] = []
    first.register_forward_hook(lambda _m, inputs, _out: seen.append(inputs[0]))
    x = torch.rand(3, 1, 72, 72)
    model(x)
    column, row = seen[0][:, 5], seen[0][:, 6]
    assert torch.equal(seen[0][:, 0], x[:, 0])
    assert torch.equal(column[:, 7, :], column[:, 0, :]) and torch.equal(row[:, :, 9], row[:, :, 0])
    assert column[0, 0, 0] == 0 and column[0, 0, 71] == 1 and row[0, 71, 0] == 1
    assert column[1, 0, 1].item() == pytest.approx(1 / 71)
    # a flipped image (--mirror) keeps the coordinates: they say where a pixel is
    seen.clear()
    model(x.flip(-1))
    assert torch.equal(seen[0][:, 5:], torch.stack((column, row), 1))


def test_without_the_options_the_network_is_the_one_before_them(tmp_path: Path) -> None:
    torch.manual_seed(2)
    plain = SideViewNet(len(GRAPH), width=4)
    assert plain.trunk[0].in_channels == 1
    assert {"frequencies", "grid"}.isdisjoint(plain.state_dict())  # old checkpoints' keys
    save_classifier(tmp_path / "p.pt", plain, {})
    payload = torch.load(tmp_path / "p.pt", weights_only=True)
    assert payload["depth_octaves"] == 0 and payload["coordinates"] is False
    old = {k: v for k, v in payload.items() if k not in ("depth_octaves", "coordinates")}
    torch.save(old, tmp_path / "old.pt")  # written before the options
    back, _ = load_classifier(tmp_path / "old.pt", torch.device("cpu"))
    stored = torch.randint(0, 256, (3, 72, 72), dtype=torch.uint8)
    assert back.depth_octaves == 0 and not back.coordinates
    pairs = zip(predict(plain, stored), predict(back, stored), strict=True)
    assert all(np.array_equal(a, b) for a, b in pairs)


def test_a_checkpoint_with_both_round_trips_and_a_bad_one_is_refused(tmp_path: Path) -> None:
    torch.manual_seed(3)
    model = SideViewNet(len(GRAPH), width=4, depth_octaves=5, coordinates=True)
    back, payload = round_trip(model, tmp_path / "f.pt")
    assert back.depth_octaves == 5 and back.coordinates
    for bad in (9, "4", True, 4.0):
        torch.save({**payload, "depth_octaves": bad}, tmp_path / "bad.pt")
        with pytest.raises(ValueError, match="bad.pt: depth_octaves must be an int in 0..8, got"):
            load_classifier(tmp_path / "bad.pt", torch.device("cpu"))
    torch.save({**payload, "coordinates": 1}, tmp_path / "bad.pt")
    with pytest.raises(ValueError, match="bad.pt: coordinates must be a bool, got 1"):
        load_classifier(tmp_path / "bad.pt", torch.device("cpu"))
    for short in ({"depth_octaves": 4}, {"coordinates": False}):  # weights for 5 and coordinates
        torch.save({**payload, **short}, tmp_path / "short.pt")
        with pytest.raises(ValueError, match="short.pt: the classifier's weights do not fit"):
            load_classifier(tmp_path / "short.pt", torch.device("cpu"))


def test_train_with_both_from_the_command_line(tmp_path: Path) -> None:
    collect(tmp_path / "d", GRAPH, 120, CollectOptions(max_height=1, seed=4, side_supersample=1))
    runner = CliRunner()
    args = ["abstraction", "train", "--data", str(tmp_path / "d"), "--out", str(tmp_path / "c.pt")]
    args += ["--epochs", "1", "--width", "4", "--held-out", "0.3", "--device", "cpu"]
    result = runner.invoke(app, [*args, "--depth-octaves", "3", "--coordinates"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.output.strip().splitlines()[-1])
    assert summary["options"]["depth_octaves"] == 3 and summary["options"]["coordinates"]
    model, meta = load_classifier(tmp_path / "c.pt", torch.device("cpu"), len(GRAPH))
    assert model.depth_octaves == 3 and model.coordinates
    assert meta["options"]["depth_octaves"] == 3 and meta["options"]["coordinates"] is True
    refused = runner.invoke(app, [*args, "--out", str(tmp_path / "x.pt"), "--depth-octaves", "9"])
    assert refused.exit_code == 2
    assert "depth_octaves must be an int in 0..8, got 9" in refused.output
    assert not (tmp_path / "x.pt").exists()
