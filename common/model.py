"""The UNet Q-network Q(s, a, s_bar, g_bar) of the paper, with a channel width multiplier.

Inputs are the 90x90 heightmap and the 24x24 in-hand image in metres (float), the
concatenated current/goal abstract-state encoding (``GoalGraph.encode_pair``) and the
holding flag. The network scales the images itself to 0..1 by the ranges they are stored
over (``heightmap_max_m``, given at construction, and ``IN_HAND_MAX_M``), so every caller
passes metres and nothing else normalises.

Layout at width 1 (channels@pixels; "res a->b" is a residual block), which follows the
reference implementation and has 10,293,218 parameters for the 157-entry state:

- heightmap encoder: 3x3 conv 1->32 + ReLU, res 32->32 (@90); max-pool, res 32->64
  (@45); max-pool, res 64->128 (@22); concatenate 32 channels of the first state+goal
  MLP (2*state_size -> 256 -> 32, broadcast); max-pool, res 160->256 (@11); max-pool,
  res 256->512 and a 1x1 conv 512->256 (@5).
- in-hand encoder: 3x3 convs 1->64 (stride 2, pad 1; 24 -> 12), 64->128 (stride 2, no
  pad; -> 5), 128->256 (pad 1), each followed by a ReLU.
- bottleneck @5: heightmap 256 + in-hand 256 + the second MLP's 64 (2*state_size ->
  256 -> 64, broadcast), res 576->256.
- decoder: each step concatenates the encoder's skip map with the bilinearly upsampled
  lower map: res 512->256 and 1x1 ->128 (@11), res 256->128 and 1x1 ->64 (@22; the skip
  is the 128-channel map before the goal channels), res 128->64 and 1x1 ->32 (@45), res
  64->32 (@90); then two 1x1 heads 32->1, the pick map (channel 0) and the place map
  (channel 1); the holding flag selects the head.

With ``meta_actions`` > 0 (h-DQN) the network also holds the meta-controller ``meta``: a
two-layer MLP from the state+goal encoding (the current state and the end goal) through
one hidden ReLU layer of 256 (times the width) to one Q-value per subgoal it may choose
(a plain Linear output; PyTorch's default initialisation, drawn after every other layer's).
It is a submodule so that published weights, checkpoints and evaluation carry it; the
Q-maps do not depend on it.

A residual block is 3x3 conv, ReLU, 3x3 conv, plus the input (or its 1x1 projection when
the channel count changes), then ReLU. Both state+goal MLPs end in a ReLU. The first heightmap conv,
the in-hand convs, the MLPs and the heads have biases; the UNet body has none, and there
are no normalisation layers. Every conv weight is Xavier-normal and every conv bias zero;
the Linear layers keep PyTorch's default initialisation (as the reference does). Weights
and activations are kept channels-last, which makes the CPU convolutions faster.

Pixel indexing follows the heightmap array: ``qmap[b, px, py]`` is the value of acting
at heightmap pixel ``[px, py]`` (px along x, py along y).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.config import INITIALISATIONS, ModelConfig
from common.episode import HEIGHTMAP_SIZE, IN_HAND_MAX_M, IN_HAND_SIZE

PICK_HEAD, PLACE_HEAD = 0, 1


def torch_device(name: str) -> torch.device:
    """``auto`` (cuda when available, else cpu), ``cpu``, ``cuda`` or ``cuda:N``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cpu":
        return torch.device("cpu")
    if name == "cuda" or name.startswith("cuda:"):
        if not torch.cuda.is_available():
            raise ValueError(f"device {name!r} requested but CUDA is not available")
        return torch.device(name)
    raise ValueError(f"unknown device {name!r} (expected auto, cpu, cuda or cuda:N)")


def _conv3(cin: int, cout: int) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, padding=1, bias=False)


def _conv1(cin: int, cout: int) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 1, bias=False)


class ResidualBlock(nn.Module):
    """3x3 conv, ReLU, 3x3 conv, plus an identity (or bias-free 1x1) shortcut, then ReLU."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = _conv3(cin, cout)
        self.conv2 = _conv3(cout, cout)
        self.shortcut = nn.Identity() if cin == cout else _conv1(cin, cout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv2(F.relu(self.conv1(x)))
        return F.relu(out + self.shortcut(x))


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(cin, hidden), nn.ReLU(), nn.Linear(hidden, cout), nn.ReLU())


def _broadcast(features: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B, C) features tiled over the spatial size of ``like`` (B, _, H, W)."""
    return features[:, :, None, None].expand(-1, -1, like.shape[2], like.shape[3])


def _up_cat(skip: torch.Tensor, lower: torch.Tensor) -> torch.Tensor:
    """The skip map and the lower map upsampled (bilinear) to its size, along channels."""
    up = F.interpolate(lower, size=skip.shape[2:], mode="bilinear", align_corners=False)
    return torch.cat([skip, up], dim=1)


def _initialise(model: nn.Module, init: str) -> None:
    """``xavier``: Xavier-normal weights and zero biases for every conv, as the reference;
    ``torch``: PyTorch's defaults everywhere. Linear layers keep the default either way."""
    if init not in INITIALISATIONS:
        raise ValueError(f"init must be one of {INITIALISATIONS}, got {init!r}")
    if init == "torch":
        return
    for m in model.modules():
        if isinstance(m, nn.Conv2d):
            nn.init.xavier_normal_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)


class QNetwork(nn.Module):
    """UNet Q-network; ``width`` multiplies every channel count and MLP hidden size
    (rounded, at least 4), ``heightmap_max_m`` is the top of the heightmap's range and
    ``init`` the initialisation (``INITIALISATIONS``); see ``Config.model``."""

    @classmethod
    def from_config(cls, state_size: int, model: ModelConfig, meta_actions: int = 0) -> QNetwork:
        """The network a run's resolved ``model`` section describes (``meta_actions``: see
        ``common.network.build_network``)."""
        return cls(state_size, model.width, model.heightmap_max_m, model.init, meta_actions)

    def __init__(
        self,
        state_size: int,
        width: float,
        heightmap_max_m: float,
        init: str = "xavier",
        meta_actions: int = 0,
    ) -> None:
        super().__init__()
        if state_size < 1:
            raise ValueError(f"state_size must be >= 1, got {state_size}")
        if meta_actions < 0:
            raise ValueError(f"meta_actions must be >= 0, got {meta_actions}")
        if width <= 0:
            raise ValueError(f"width must be > 0, got {width}")
        if not heightmap_max_m > 0:
            raise ValueError(f"heightmap_max_m must be > 0, got {heightmap_max_m}")
        self.state_size = state_size
        self.width = width
        self.heightmap_max_m = heightmap_max_m

        def c(n: int) -> int:
            return max(4, round(n * width))

        c32, c64, c128, c256, c512 = c(32), c(64), c(128), c(256), c(512)
        sg_in = 2 * state_size
        # Heightmap encoder.
        self.stem = nn.Conv2d(1, c32, 3, padding=1)
        self.enc1 = ResidualBlock(c32, c32)  # 90
        self.enc2 = ResidualBlock(c32, c64)  # 45
        self.enc3 = ResidualBlock(c64, c128)  # 22
        self.goal_mlp = _mlp(sg_in, c256, c32)
        self.enc4 = ResidualBlock(c128 + c32, c256)  # 11
        self.enc5 = ResidualBlock(c256, c512)  # 5
        self.enc5_out = _conv1(c512, c256)
        # In-hand encoder, 24 -> 12 -> 5 -> 5.
        self.hand = nn.Sequential(
            nn.Conv2d(1, c64, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(c64, c128, 3, stride=2),
            nn.ReLU(),
            nn.Conv2d(c128, c256, 3, padding=1),
            nn.ReLU(),
        )
        self.hand_goal_mlp = _mlp(sg_in, c256, c64)
        self.bottom = ResidualBlock(c256 + c256 + c64, c256)  # 5
        # Decoder: skip + upsampled lower map.
        self.dec4 = ResidualBlock(c256 + c256, c256)  # 11
        self.dec4_out = _conv1(c256, c128)
        self.dec3 = ResidualBlock(c128 + c128, c128)  # 22
        self.dec3_out = _conv1(c128, c64)
        self.dec2 = ResidualBlock(c64 + c64, c64)  # 45
        self.dec2_out = _conv1(c64, c32)
        self.dec1 = ResidualBlock(c32 + c32, c32)  # 90
        self.pick_head = nn.Conv2d(c32, 1, 1)
        self.place_head = nn.Conv2d(c32, 1, 1)
        _initialise(self, init)
        self.meta_actions = meta_actions
        if meta_actions:  # made last, so the layers above draw the same initial weights
            self.meta = nn.Sequential(
                nn.Linear(sg_in, c256), nn.ReLU(), nn.Linear(c256, meta_actions)
            )
        self.to(memory_format=torch.channels_last)

    def q_maps(
        self, heightmap: torch.Tensor, in_hand: torch.Tensor, state_goal: torch.Tensor
    ) -> torch.Tensor:
        """Both heads, (B, 2, 90, 90): channel 0 the pick map, channel 1 the place map."""
        self._check_inputs(heightmap, in_hand, state_goal)
        x = (heightmap / self.heightmap_max_m).clamp(0.0, 1.0)  # as stored: clipped to the range
        x = x.contiguous(memory_format=torch.channels_last)
        e1 = self.enc1(F.relu(self.stem(x)))  # 90
        e2 = self.enc2(F.max_pool2d(e1, 2))  # 45
        e3 = self.enc3(F.max_pool2d(e2, 2))  # 22
        e3g = torch.cat([e3, _broadcast(self.goal_mlp(state_goal), e3)], dim=1)
        e4 = self.enc4(F.max_pool2d(e3g, 2))  # 11
        e5 = self.enc5_out(self.enc5(F.max_pool2d(e4, 2)))  # 5

        h = self.hand((in_hand / IN_HAND_MAX_M).contiguous(memory_format=torch.channels_last))
        goal5 = _broadcast(self.hand_goal_mlp(state_goal), e5)
        d = self.bottom(torch.cat([e5, h, goal5], dim=1))  # 5

        d = self.dec4_out(self.dec4(_up_cat(e4, d)))  # 11
        d = self.dec3_out(self.dec3(_up_cat(e3, d)))  # 22
        d = self.dec2_out(self.dec2(_up_cat(e2, d)))  # 45
        d = self.dec1(_up_cat(e1, d))  # 90
        return torch.cat([self.pick_head(d), self.place_head(d)], dim=1)

    def forward(
        self,
        heightmap: torch.Tensor,
        in_hand: torch.Tensor,
        state_goal: torch.Tensor,
        holding: torch.Tensor,
    ) -> torch.Tensor:
        """(B, 90, 90) Q-map of the head ``holding`` selects: pick when False, place when True."""
        maps = self.q_maps(heightmap, in_hand, state_goal)
        if holding.shape != (maps.shape[0],):
            raise ValueError(f"holding must have shape ({maps.shape[0]},), got {holding.shape}")
        return maps[torch.arange(maps.shape[0], device=maps.device), holding.long()]

    def meta_q(self, state_goal: torch.Tensor) -> torch.Tensor:
        """(B, meta_actions) meta-controller Q-values of ``state_goal`` (B, 2*state_size):
        the encoding of the current state and the end goal."""
        if not self.meta_actions:
            raise ValueError("this network has no meta-controller (meta_actions = 0)")
        if tuple(state_goal.shape[1:]) != (2 * self.state_size,):
            raise ValueError(
                f"state_goal must have shape (B, {2 * self.state_size}), "
                f"got {tuple(state_goal.shape)}"
            )
        return self.meta(state_goal)

    def _check_inputs(
        self, heightmap: torch.Tensor, in_hand: torch.Tensor, state_goal: torch.Tensor
    ) -> None:
        b = heightmap.shape[0]
        wants = {
            "heightmap": (heightmap, (b, 1, HEIGHTMAP_SIZE, HEIGHTMAP_SIZE)),
            "in_hand": (in_hand, (b, 1, IN_HAND_SIZE, IN_HAND_SIZE)),
            "state_goal": (state_goal, (b, 2 * self.state_size)),
        }
        for name, (tensor, shape) in wants.items():
            if tuple(tensor.shape) != shape:
                raise ValueError(f"{name} must have shape {shape}, got {tuple(tensor.shape)}")


def parameter_count(model: nn.Module) -> int:
    """Number of trainable parameters."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def load_weights(model: nn.Module, weights: dict[str, np.ndarray]) -> None:
    """Load tensors by name into ``model``; raises ValueError naming a missing, unexpected
    or mis-shaped tensor before anything is changed."""
    own = model.state_dict()
    missing = sorted(set(own) - set(weights))
    if missing:
        raise ValueError(f"weights lack tensor {missing[0]!r} ({len(missing)} missing)")
    unexpected = sorted(set(weights) - set(own))
    if unexpected:
        raise ValueError(f"weights hold unknown tensor {unexpected[0]!r}")
    for name, array in weights.items():
        if tuple(array.shape) != tuple(own[name].shape):
            raise ValueError(
                f"tensor {name!r} has shape {tuple(array.shape)}, expected {tuple(own[name].shape)}"
            )
    model.load_state_dict({name: torch.from_numpy(np.asarray(a)) for name, a in weights.items()})
