"""The UNet Q-network: shapes, head selection, size, pixel indexing, weights by name."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from common.goal_graph import default_graph
from common.model import (
    PICK_HEAD,
    PLACE_HEAD,
    QNetwork,
    load_weights,
    parameter_count,
    torch_device,
    weights_to_numpy,
)

STATE_SIZE = default_graph().state_size
PAPER_PARAMETERS = 10.3e6


def inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    heightmap = torch.rand(batch, 1, 90, 90, generator=g) * 0.1
    in_hand = torch.rand(batch, 1, 24, 24, generator=g) * 0.03
    state_goal = torch.zeros(batch, 2 * STATE_SIZE)
    state_goal[:, 0] = 1.0
    state_goal[:, STATE_SIZE + 5] = 1.0
    return heightmap, in_hand, state_goal


@pytest.fixture(scope="module")
def small() -> QNetwork:
    torch.manual_seed(0)
    return QNetwork(STATE_SIZE, width=0.125).eval()


def test_shapes_and_head_selection(small: QNetwork) -> None:
    hm, ih, sg = inputs(3)
    holding = torch.tensor([False, True, False])
    with torch.no_grad():
        maps = small.q_maps(hm, ih, sg)
        q = small(hm, ih, sg, holding)
    assert maps.shape == (3, 2, 90, 90)
    assert q.shape == (3, 90, 90)
    assert torch.equal(q[0], maps[0, PICK_HEAD])
    assert torch.equal(q[1], maps[1, PLACE_HEAD])
    assert torch.equal(q[2], maps[2, PICK_HEAD])
    assert not torch.equal(maps[1, PICK_HEAD], maps[1, PLACE_HEAD])


def test_paper_width_parameter_count() -> None:
    count = parameter_count(QNetwork(STATE_SIZE, width=1.0))
    print(f"QNetwork width 1.0: {count} parameters")
    assert abs(count - PAPER_PARAMETERS) / PAPER_PARAMETERS < 0.02


def test_no_bias_no_normalisation() -> None:
    model = QNetwork(STATE_SIZE, width=0.25)
    assert not [name for name, _ in model.named_parameters() if name.endswith("bias")]
    norms = (nn.BatchNorm2d, nn.BatchNorm1d, nn.GroupNorm, nn.LayerNorm, nn.InstanceNorm2d)
    assert not [m for m in model.modules() if isinstance(m, norms)]


def test_width_scales_channels_with_a_floor_of_four() -> None:
    assert QNetwork(STATE_SIZE, width=1.0).stem.out_channels == 32
    assert QNetwork(STATE_SIZE, width=0.25).enc5.conv1.out_channels == 128
    tiny = QNetwork(STATE_SIZE, width=0.01)
    assert tiny.stem.out_channels == 4
    assert tiny.enc5.conv1.out_channels == 5  # round(512 * 0.01)
    assert parameter_count(QNetwork(STATE_SIZE, 0.5)) < parameter_count(QNetwork(STATE_SIZE, 1.0))


def test_qmap_is_indexed_like_the_heightmap(small: QNetwork) -> None:
    """A bump at heightmap[px, py] changes the Q-map most near qmap[px, py]."""
    hm, ih, sg = inputs(1)
    bumped = hm.clone()
    px, py = 12, 70
    bumped[0, 0, px - 1 : px + 2, py - 1 : py + 2] += 0.05
    with torch.no_grad():
        delta = (small.q_maps(bumped, ih, sg) - small.q_maps(hm, ih, sg)).abs()[0, PICK_HEAD]
    ix, iy = np.unravel_index(int(delta.argmax()), delta.shape)
    assert abs(int(ix) - px) <= 3 and abs(int(iy) - py) <= 3
    assert delta[px, py] > 10 * delta[py, px]


def test_images_are_normalised_inside_the_network(small: QNetwork) -> None:
    """Metres in, 0..1 into the first convolutions: heightmap / 0.16 m, in-hand / 0.03 m."""
    seen: dict[str, torch.Tensor] = {}
    hooks = [
        small.stem.register_forward_hook(lambda m, a, out: seen.update(stem=a[0])),
        small.hand_stem.register_forward_hook(lambda m, a, out: seen.update(hand=a[0])),
    ]
    hm, ih, sg = inputs(1)
    with torch.no_grad():
        small.q_maps(torch.full_like(hm, 0.08), torch.full_like(ih, 0.015), sg)
    for hook in hooks:
        hook.remove()
    assert torch.allclose(seen["stem"], torch.full_like(hm, 0.5))
    assert torch.allclose(seen["hand"], torch.full_like(ih, 0.5))


@pytest.mark.parametrize(
    ("name", "shapes"),
    [
        ("heightmap", ((2, 1, 64, 64), (2, 1, 24, 24), (2, 2 * STATE_SIZE))),
        ("in_hand", ((2, 1, 90, 90), (2, 24, 24), (2, 2 * STATE_SIZE))),
        ("state_goal", ((2, 1, 90, 90), (2, 1, 24, 24), (2, STATE_SIZE))),
    ],
)
def test_bad_input_shapes_are_named(small: QNetwork, name: str, shapes: tuple) -> None:
    hm, ih, sg = (torch.zeros(s) for s in shapes)
    with pytest.raises(ValueError, match=name):
        small.q_maps(hm, ih, sg)


def test_holding_shape_is_checked(small: QNetwork) -> None:
    hm, ih, sg = inputs(2)
    with pytest.raises(ValueError, match="holding"):
        small(hm, ih, sg, torch.tensor([True]))


def test_bad_constructor_arguments() -> None:
    with pytest.raises(ValueError, match="width"):
        QNetwork(STATE_SIZE, width=0.0)
    with pytest.raises(ValueError, match="state_size"):
        QNetwork(0)


def test_torch_device(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert torch_device("auto") == torch.device("cpu")
    assert torch_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match="CUDA is not available"):
        torch_device("cuda")
    with pytest.raises(ValueError, match="'tpu'"):
        torch_device("tpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert torch_device("auto") == torch.device("cuda")
    assert torch_device("cuda:1") == torch.device("cuda:1")


def test_weights_round_trip_by_name(small: QNetwork) -> None:
    torch.manual_seed(1)
    other = QNetwork(STATE_SIZE, width=0.125).eval()
    hm, ih, sg = inputs(2)
    with torch.no_grad():
        assert not torch.equal(other.q_maps(hm, ih, sg), small.q_maps(hm, ih, sg))
        weights = weights_to_numpy(small)
        assert all(isinstance(a, np.ndarray) for a in weights.values())
        load_weights(other, weights)
        assert torch.equal(other.q_maps(hm, ih, sg), small.q_maps(hm, ih, sg))


def test_load_weights_names_what_is_wrong(small: QNetwork) -> None:
    weights = weights_to_numpy(small)
    missing = dict(weights)
    del missing["heads.weight"]
    with pytest.raises(ValueError, match="heads.weight"):
        load_weights(small, missing)
    with pytest.raises(ValueError, match="'extra.weight'"):
        load_weights(small, {**weights, "extra.weight": np.zeros(1, np.float32)})
    wrong = {**weights, "stem.weight": np.zeros((1, 1, 3, 3), np.float32)}
    with pytest.raises(ValueError, match="stem.weight"):
        load_weights(small, wrong)
