"""The side-view classifier's training precision (bfloat16 autocast) and its
channels-last layout: both must leave what the classifier learns and predicts intact."""

from __future__ import annotations

import copy
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from common.goal_graph import default_graph
from common.precision import forward_precision
from services.abstraction import train as train_module
from services.abstraction.classifier import (
    SideViewNet,
    load_classifier,
    predict,
    save_classifier,
)
from services.abstraction.collect import CollectOptions, collect
from services.abstraction.dataset import load_pairs
from services.abstraction.train import TrainOptions, train_classifier
from services.cli.main import app

GRAPH = default_graph()
CPU = torch.device("cpu")


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


@pytest.fixture(scope="module")
def lambda1(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("precision") / "d"
    collect(folder, GRAPH, 360, CollectOptions(max_height=1, wrong_place_prob=0.0, seed=5))
    return folder


def test_a_bf16_classifier_learns_lambda1_side_views(lambda1: Path) -> None:
    pairs, _, graph = load_pairs(lambda1)
    options = TrainOptions(
        epochs=20,
        batch_size=16,
        held_out=0.25,
        width=8,
        augment=False,
        lr_schedule="constant",
        precision="bf16",
    )
    _, history = train_classifier(pairs, graph, options, CPU)
    assert history[-1].held_out_accuracy >= 0.95


def test_bf16_autocasts_the_training_forward_pass_and_nothing_else(lambda1: Path) -> None:
    pairs, _, graph = load_pairs(lambda1)
    model = SideViewNet(len(graph), width=4)
    x = torch.rand(2, 1, 72, 72)
    with forward_precision("bf16", CPU):
        assert model(x)[0].dtype == torch.bfloat16
    with forward_precision("fp32", CPU):
        assert model(x)[0].dtype == torch.float32
    base = TrainOptions(epochs=1, batch_size=16, held_out=0.25, width=4, augment=False)
    weights = {
        p: train_classifier(pairs, graph, replace(base, precision=p), CPU)[0].trunk[0].weight
        for p in ("fp32", "bf16")
    }
    assert all(w.dtype == torch.float32 for w in weights.values())  # master weights stay fp32
    assert not torch.equal(weights["fp32"], weights["bf16"])  # the option reaches the update
    again = train_classifier(pairs, graph, base, CPU)[0].trunk[0].weight
    assert torch.equal(again, weights["fp32"])  # and a fp32 run is repeatable


def test_held_out_accuracy_of_a_bf16_run_is_measured_without_autocast(
    lambda1: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    pairs, _, graph = load_pairs(lambda1)
    calls = []

    def checked_predict(*args: object) -> tuple[np.ndarray, np.ndarray]:
        calls.append(torch.is_autocast_enabled("cpu"))
        return predict(*args)

    monkeypatch.setattr(train_module, "predict", checked_predict)
    options = TrainOptions(epochs=2, batch_size=16, held_out=0.25, width=4, precision="bf16")
    train_classifier(pairs, graph, options, CPU)
    assert calls == [False, False]


def test_a_bad_precision_is_refused_before_any_work(tmp_path: Path, lambda1: Path) -> None:
    with pytest.raises(ValueError, match="precision must be one of fp32, bf16, got 'fp16'"):
        TrainOptions(precision="fp16")  # type: ignore[arg-type]
    out = tmp_path / "c.pt"
    args = ["abstraction", "train", "--data", str(lambda1), "--out", str(out)]
    result = CliRunner().invoke(app, [*args, "--precision", "fp16", "--device", "cpu"])
    assert result.exit_code != 0 and "precision must be one of fp32, bf16" in result.output
    assert not out.exists()


def test_the_cli_records_the_precision_in_the_checkpoint(tmp_path: Path, lambda1: Path) -> None:
    out = tmp_path / "c.pt"
    args = ["abstraction", "train", "--data", str(lambda1), "--out", str(out), "--epochs", "1"]
    result = CliRunner().invoke(
        app, [*args, "--width", "4", "--precision", "bf16", "--device", "cpu", "--threads", "1"]
    )
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout.strip().splitlines()[-1])
    assert summary["options"]["precision"] == "bf16"
    model, meta = load_classifier(out, CPU, len(GRAPH))
    assert meta["options"]["precision"] == "bf16"
    assert next(model.parameters()).dtype == torch.float32


def test_a_checkpoint_of_contiguous_weights_loads_into_the_channels_last_net(
    tmp_path: Path,
) -> None:
    torch.manual_seed(1)
    model = SideViewNet(len(GRAPH), width=4).eval()
    save_classifier(tmp_path / "c.pt", model, {})
    payload = torch.load(tmp_path / "c.pt", weights_only=True)
    payload["weights"] = {k: v.contiguous() for k, v in payload["weights"].items()}
    assert payload["weights"]["trunk.2.weight"].is_contiguous()  # as checkpoints before
    torch.save(payload, tmp_path / "old.pt")
    back, _ = load_classifier(tmp_path / "old.pt", CPU, len(GRAPH))
    assert back.trunk[2].weight.is_contiguous(memory_format=torch.channels_last)
    x = torch.rand(3, 1, 72, 72)
    with torch.no_grad():
        assert all(torch.equal(a, b) for a, b in zip(model(x), back(x), strict=True))


def test_the_channels_last_layout_changes_no_prediction() -> None:
    torch.manual_seed(0)
    model = SideViewNet(len(GRAPH), width=4).eval()
    assert all(
        layer.weight.is_contiguous(memory_format=torch.channels_last)
        for layer in model.trunk
        if isinstance(layer, torch.nn.Conv2d)
    )
    plain = copy.deepcopy(model).to(memory_format=torch.contiguous_format)
    x = torch.rand(5, 1, 72, 72)
    with torch.no_grad():
        ours = model(x)
        features = plain.trunk(x)  # every tensor in the default layout
        theirs = (plain.structure_head(features), plain.flag_head(features))
    assert plain.trunk[2].weight.is_contiguous()
    for a, b in zip(ours, theirs, strict=True):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-5)
