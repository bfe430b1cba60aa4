"""The classifier's auxiliary layer head: the layer targets the graph gives, the loss it adds,
its checkpoint, and that it learns to read each layer."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from common.goal_graph import default_graph, novel_graph
from services.abstraction.classifier import (
    SideViewNet,
    load_classifier,
    loss_fn,
    predict,
    to_input,
)
from services.abstraction.collect import CollectOptions, collect
from services.abstraction.dataset import load_pairs
from services.abstraction.train import TrainOptions, scene_split, train_classifier
from tests.classifier_files import round_trip

GRAPH = default_graph()


@pytest.fixture(autouse=True)
def _one_thread() -> None:
    torch.set_num_threads(1)


def test_layer_table_gives_each_layer_its_type_and_none_above_the_top() -> None:
    table = GRAPH.layer_table
    assert table.shape == (156, 5) and table.dtype == np.int64
    assert list(GRAPH.layers) == ["c__", "__c", "c_c", "_b_", "_r_"]
    assert table[GRAPH.index("c_c,_b_")].tolist() == [3, 4, 0, 0, 0]
    assert table[GRAPH.index("c_c,c_c,c__")].tolist() == [3, 3, 1, 0, 0]
    assert table[GRAPH.root].tolist() == [0, 0, 0, 0, 0]
    heights = np.array([GRAPH.height(i) for i in range(len(GRAPH))])
    assert np.array_equal((table > 0).sum(1), heights)
    assert np.array_equal(table[:, 1:] > 0, (table[:, 1:] > 0) & (table[:, :-1] > 0))
    novel = novel_graph("t,y")
    assert np.array_equal(novel.layer_table[: len(GRAPH)], table)  # old indices keep theirs
    y_pair = list(novel.layers).index("y_y") + 1
    assert novel.layer_table[novel.index("y_y,t__")].tolist()[:1] == [y_pair]


def test_the_layer_head_adds_its_mean_cross_entropy_to_the_loss() -> None:
    torch.manual_seed(0)
    model = SideViewNet(len(GRAPH), width=4, layer_head=(5, 6))
    x = torch.rand(8, 1, 72, 72)
    s, f, layers = model(x)
    assert s.shape == (8, 156) and f.shape == (8, 2) and layers.shape == (8, 5, 6)
    structures = torch.randint(0, 156, (8,))
    flags = torch.randint(0, 2, (8,))
    targets = torch.from_numpy(GRAPH.layer_table)[structures]
    ce = torch.nn.functional.cross_entropy
    per_layer = ce(layers.reshape(40, 6), targets.reshape(40))
    both = loss_fn((s, f), structures, flags)
    assert torch.allclose(loss_fn((s, f, layers), structures, flags, targets), both + per_layer)
    with pytest.raises(ValueError, match="a layer head needs layer targets"):
        loss_fn((s, f, layers), structures, flags)
    stored = torch.randint(0, 256, (3, 72, 72), dtype=torch.uint8)
    plain = SideViewNet(len(GRAPH), width=4)
    plain.load_state_dict({k: v for k, v in model.state_dict().items() if "layers" not in k})
    with_head, without = predict(model, stored), predict(plain, stored)
    assert all(np.array_equal(a, b) for a, b in zip(with_head, without, strict=True))


def test_a_layer_head_checkpoint_round_trips_and_a_bad_one_is_refused(tmp_path: Path) -> None:
    torch.manual_seed(1)
    model = SideViewNet(len(GRAPH), width=4, layer_head=(5, 6))
    back, payload = round_trip(model, tmp_path / "l.pt")
    assert back.layer_head == (5, 6)
    for bad, message in (
        ([5], "layer_head must be null or \\[layers, classes\\], got \\[5\\]"),
        ([5, 0], "layer_head must be \\(layers, classes\\) >= 1"),
    ):
        torch.save({**payload, "layer_head": bad}, tmp_path / "bad.pt")
        with pytest.raises(ValueError, match=f"bad.pt: .*{message}"):
            load_classifier(tmp_path / "bad.pt", torch.device("cpu"))
    old = {k: v for k, v in payload.items() if k != "layer_head"}
    old["weights"] = {k: v for k, v in payload["weights"].items() if "layers" not in k}
    torch.save(old, tmp_path / "old.pt")  # from before the option: no layer head
    assert load_classifier(tmp_path / "old.pt", torch.device("cpu"))[0].layer_head is None


def test_the_layer_head_learns_to_read_each_layer(tmp_path: Path) -> None:
    options = CollectOptions(max_height=2, wrong_place_prob=0.0, seed=5, side_supersample=1)
    collect(tmp_path / "d", GRAPH, 400, options)
    pairs, _, graph = load_pairs(tmp_path / "d")
    train = TrainOptions(
        epochs=12, batch_size=16, width=8, augment=False, lr_schedule="constant", layer_head=True
    )
    model, history = train_classifier(pairs, graph, train, torch.device("cpu"))
    assert model.layer_head == (5, 6)
    rows = scene_split(pairs.scenes, train)[0]
    with torch.no_grad():
        layers = model.eval()(to_input(torch.from_numpy(pairs.images[rows])))[2].argmax(2)
    truth = graph.layer_table[pairs.structures[rows]]
    assert float(np.mean(layers.numpy() == truth)) >= 0.95
    assert history[-1].held_out_accuracy > history[0].held_out_accuracy
