"""The UNet Q-network: shapes, head selection, the reference layout and size, init,
pixel indexing, weights by name."""

from __future__ import annotations

import math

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
)

STATE_SIZE = default_graph().state_size
REFERENCE_PARAMETERS = 10_293_218  # the reference network at width 1, 157-entry state
HEIGHTMAP_MAX_M = 0.04  # the reference range at max height 1


def weights_to_numpy(model: nn.Module) -> dict[str, np.ndarray]:
    """The model's tensors by name as numpy arrays, as a weights message carries them."""
    return {name: t.detach().numpy().copy() for name, t in model.state_dict().items()}


def inputs(batch: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    heightmap = torch.rand(batch, 1, 90, 90, generator=g) * HEIGHTMAP_MAX_M
    in_hand = torch.rand(batch, 1, 24, 24, generator=g) * 0.03
    state_goal = torch.zeros(batch, 2 * STATE_SIZE)
    state_goal[:, 0] = 1.0
    state_goal[:, STATE_SIZE + 5] = 1.0
    return heightmap, in_hand, state_goal


@pytest.fixture(scope="module")
def small() -> QNetwork:
    torch.manual_seed(0)
    return QNetwork(STATE_SIZE, 0.125, HEIGHTMAP_MAX_M).eval()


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


@pytest.mark.parametrize("width", [1.0, 0.25])
def test_shapes_at_full_and_quarter_width(width: float) -> None:
    torch.manual_seed(0)
    model = QNetwork(STATE_SIZE, width, HEIGHTMAP_MAX_M).eval()
    hm, ih, sg = inputs(2)
    with torch.no_grad():
        maps = model.q_maps(hm, ih, sg)
        q = model(hm, ih, sg, torch.tensor([True, False]))
    assert maps.shape == (2, 2, 90, 90)
    assert q.shape == (2, 90, 90)
    assert torch.equal(q[0], maps[0, PLACE_HEAD]) and torch.equal(q[1], maps[1, PICK_HEAD])
    assert torch.isfinite(maps).all()


def test_reference_parameter_count() -> None:
    assert STATE_SIZE == 157
    assert parameter_count(QNetwork(STATE_SIZE, 1.0, HEIGHTMAP_MAX_M)) == REFERENCE_PARAMETERS


def test_reference_layout_at_width_one() -> None:
    """Channel counts and feature-map sizes of the reference network (see the docstring)."""
    model = QNetwork(STATE_SIZE, 1.0, HEIGHTMAP_MAX_M).eval()
    convs_in_out = {
        "stem": (1, 32),
        "enc1.conv1": (32, 32),
        "enc2.conv1": (32, 64),
        "enc3.conv1": (64, 128),
        "enc4.conv1": (160, 256),
        "enc5.conv1": (256, 512),
        "enc5_out": (512, 256),
        "hand.0": (1, 64),
        "hand.2": (64, 128),
        "hand.4": (128, 256),
        "bottom.conv1": (576, 256),
        "dec4.conv1": (512, 256),
        "dec4_out": (256, 128),
        "dec3.conv1": (256, 128),
        "dec3_out": (128, 64),
        "dec2.conv1": (128, 64),
        "dec2_out": (64, 32),
        "dec1.conv1": (64, 32),
        "pick_head": (32, 1),
        "place_head": (32, 1),
    }
    modules = dict(model.named_modules())
    for name, (cin, cout) in convs_in_out.items():
        assert (modules[name].in_channels, modules[name].out_channels) == (cin, cout), name
    assert isinstance(model.enc1.shortcut, nn.Identity)
    assert model.enc2.shortcut.kernel_size == (1, 1)
    mlp_shapes = [
        (m.in_features, m.out_features) for m in model.goal_mlp if isinstance(m, nn.Linear)
    ]
    assert mlp_shapes == [(314, 256), (256, 32)]
    mlp_shapes = [
        (m.in_features, m.out_features) for m in model.hand_goal_mlp if isinstance(m, nn.Linear)
    ]
    assert mlp_shapes == [(314, 256), (256, 64)]
    assert isinstance(model.goal_mlp[-1], nn.ReLU) and isinstance(model.hand_goal_mlp[-1], nn.ReLU)

    sizes: dict[str, tuple[int, ...]] = {}
    hooks = [
        modules[name].register_forward_hook(
            lambda m, a, out, name=name: sizes.update({name: tuple(out.shape[1:])})
        )
        for name in ("enc1", "enc2", "enc3", "enc4", "enc5_out", "hand", "bottom", "dec4_out")
        + ("dec3_out", "dec2_out", "dec1")
    ]
    hm, ih, sg = inputs(1)
    with torch.no_grad():
        model.q_maps(hm, ih, sg)
    for hook in hooks:
        hook.remove()
    assert sizes == {
        "enc1": (32, 90, 90),
        "enc2": (64, 45, 45),
        "enc3": (128, 22, 22),
        "enc4": (256, 11, 11),
        "enc5_out": (256, 5, 5),
        "hand": (256, 5, 5),
        "bottom": (256, 5, 5),
        "dec4_out": (128, 11, 11),
        "dec3_out": (64, 22, 22),
        "dec2_out": (32, 45, 45),
        "dec1": (32, 90, 90),
    }


def test_biases_only_outside_the_body_and_no_normalisation() -> None:
    model = QNetwork(STATE_SIZE, 0.25, HEIGHTMAP_MAX_M)
    with_bias = {name for name, m in model.named_modules() if getattr(m, "bias", None) is not None}
    assert with_bias == {
        "stem",
        "hand.0",
        "hand.2",
        "hand.4",
        "goal_mlp.0",
        "goal_mlp.2",
        "hand_goal_mlp.0",
        "hand_goal_mlp.2",
        "pick_head",
        "place_head",
    }
    norms = (nn.BatchNorm2d, nn.BatchNorm1d, nn.GroupNorm, nn.LayerNorm, nn.InstanceNorm2d)
    assert not [m for m in model.modules() if isinstance(m, norms)]


def test_convs_are_xavier_normal_with_zero_biases() -> None:
    torch.manual_seed(0)
    model = QNetwork(STATE_SIZE, 1.0, HEIGHTMAP_MAX_M)
    convs = [(n, m) for n, m in model.named_modules() if isinstance(m, nn.Conv2d)]
    assert len(convs) == 39
    for name, conv in convs:
        w = conv.weight.detach()
        k = w.shape[2] * w.shape[3]
        expected = math.sqrt(2.0 / (w.shape[1] * k + w.shape[0] * k))
        if w.numel() >= 1000:
            assert abs(float(w.std()) / expected - 1) < 0.15, name
            assert abs(float(w.mean())) < 0.2 * expected, name
        if w.numel() >= 100_000:  # normal, not uniform: ~4.6% of weights lie beyond 2 sigma
            tail = float((w.abs() > 2 * expected).float().mean())
            assert 0.035 < tail < 0.06, (name, tail)
        if conv.bias is not None:
            assert torch.equal(conv.bias, torch.zeros_like(conv.bias)), name


def test_goal_mlps_end_in_relu(small: QNetwork) -> None:
    sg = torch.randn(16, 2 * STATE_SIZE)
    with torch.no_grad():
        assert (small.goal_mlp(sg) >= 0).all() and (small.hand_goal_mlp(sg) >= 0).all()


def test_torch_init_keeps_pytorchs_defaults() -> None:
    """``model.init = "torch"``: convs keep kaiming-uniform(a=sqrt(5)), std 1/sqrt(3 fan_in)."""
    torch.manual_seed(0)
    net = QNetwork(STATE_SIZE, 1.0, HEIGHTMAP_MAX_M, "torch")
    w = net.enc4.conv1.weight.detach()
    fan_in = w.shape[1] * w.shape[2] * w.shape[3]
    assert float(w.std()) == pytest.approx((3 * fan_in) ** -0.5, rel=0.05)
    with pytest.raises(ValueError, match="init must be one of"):
        QNetwork(STATE_SIZE, 0.125, HEIGHTMAP_MAX_M, "he")


def test_width_scales_channels_with_a_floor_of_four() -> None:
    assert QNetwork(STATE_SIZE, 1.0, HEIGHTMAP_MAX_M).stem.out_channels == 32
    quarter = QNetwork(STATE_SIZE, 0.25, HEIGHTMAP_MAX_M)
    assert quarter.enc5.conv1.out_channels == 128
    assert quarter.goal_mlp[0].out_features == 64  # MLP hidden sizes scale too
    tiny = QNetwork(STATE_SIZE, 0.01, HEIGHTMAP_MAX_M)
    assert tiny.stem.out_channels == 4
    assert tiny.enc5.conv1.out_channels == 5  # round(512 * 0.01)
    half = parameter_count(QNetwork(STATE_SIZE, 0.5, HEIGHTMAP_MAX_M))
    assert parameter_count(quarter) < half < REFERENCE_PARAMETERS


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
    """Metres in, 0..1 into the first convolutions: heightmap / heightmap_max_m (0.04 m
    here), in-hand / 0.03 m."""
    seen: dict[str, torch.Tensor] = {}
    hooks = [
        small.stem.register_forward_hook(lambda m, a, out: seen.update(stem=a[0])),
        small.hand.register_forward_hook(lambda m, a, out: seen.update(hand=a[0])),
    ]
    hm, ih, sg = inputs(1)
    with torch.no_grad():
        small.q_maps(torch.full_like(hm, 0.02), torch.full_like(ih, 0.015), sg)
    for hook in hooks:
        hook.remove()
    assert torch.allclose(seen["stem"], torch.full_like(hm, 0.5))
    assert torch.allclose(seen["hand"], torch.full_like(ih, 0.5))


def test_heights_above_the_range_are_clipped_as_in_storage(small: QNetwork) -> None:
    """Acting sees what training sees: replay stores heightmaps clipped to 0..heightmap_max_m,
    so the network clips metres the same way."""
    hm, ih, sg = inputs(1)
    tall = hm.clone()
    tall[0, 0, 40:50, 40:50] = 0.07  # a second layer, above the 0.04 m range
    at_top = hm.clone()
    at_top[0, 0, 40:50, 40:50] = 0.04
    with torch.no_grad():
        assert torch.equal(small.q_maps(tall, ih, sg), small.q_maps(at_top, ih, sg))
        assert not torch.equal(small.q_maps(at_top, ih, sg), small.q_maps(hm, ih, sg))


def test_the_range_sets_the_contrast() -> None:
    """The same scene in a range four times as tall reads as a quarter of the contrast."""
    torch.manual_seed(0)
    near, far = QNetwork(STATE_SIZE, 0.125, 0.04), QNetwork(STATE_SIZE, 0.125, 0.16)
    far.load_state_dict(near.state_dict())
    hm, ih, sg = inputs(1)
    with torch.no_grad():
        assert torch.allclose(near.q_maps(hm / 4, ih, sg), far.q_maps(hm, ih, sg), atol=1e-6)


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
        QNetwork(STATE_SIZE, 0.0, HEIGHTMAP_MAX_M)
    with pytest.raises(ValueError, match="state_size"):
        QNetwork(0, 1.0, HEIGHTMAP_MAX_M)
    with pytest.raises(ValueError, match="heightmap_max_m"):
        QNetwork(STATE_SIZE, 1.0, 0.0)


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
    other = QNetwork(STATE_SIZE, 0.125, HEIGHTMAP_MAX_M).eval()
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
    del missing["place_head.weight"]
    with pytest.raises(ValueError, match="place_head.weight"):
        load_weights(small, missing)
    with pytest.raises(ValueError, match="'extra.weight'"):
        load_weights(small, {**weights, "extra.weight": np.zeros(1, np.float32)})
    wrong = {**weights, "stem.weight": np.zeros((1, 1, 3, 3), np.float32)}
    with pytest.raises(ValueError, match="stem.weight"):
        load_weights(small, wrong)
