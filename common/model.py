"""The UNet Q-network Q(s, a, s_bar, g_bar) of the paper, with a channel width multiplier.

Inputs are the 90x90 heightmap and the 24x24 in-hand image in metres (float), the
concatenated current/goal abstract-state encoding (``GoalGraph.encode_pair``) and the
holding flag. The network scales the images itself to 0..1 by fixed constants
(``HEIGHTMAP_SCALE_M``, ``IN_HAND_SCALE_M``, the ranges images are stored over), so every
caller passes metres and nothing else normalises.

Layout at width 1 (channels@pixels): heightmap encoder 32@90, 64@45, 128@22; the
state+goal MLP (2*state_size -> 256 -> 32) broadcast and concatenated at 22x22; then
256@11 and 512@5. The in-hand encoder (a valid 3x3 convolution, then 32@22, 64@11,
256@5) and a second MLP (-> 64, broadcast) join the 512@5 map. A bilinear decoder with
skip connections climbs back to 32@90, and two 1x1 heads give the pick map (channel 0)
and the place map (channel 1); the holding flag selects the head. Residual blocks,
ReLU, no normalisation layers and no biases. Weights and activations are kept
channels-last, which makes the CPU convolutions about a quarter faster.

Pixel indexing follows the heightmap array: ``qmap[b, px, py]`` is the value of acting
at heightmap pixel ``[px, py]`` (px along x, py along y).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from common.episode import HEIGHTMAP_MAX_M, HEIGHTMAP_SIZE, IN_HAND_MAX_M, IN_HAND_SIZE

HEIGHTMAP_SCALE_M = HEIGHTMAP_MAX_M
IN_HAND_SCALE_M = IN_HAND_MAX_M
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


def _conv3(cin: int, cout: int, padding: int = 1) -> nn.Conv2d:
    return nn.Conv2d(cin, cout, 3, padding=padding, bias=False)


class ResidualBlock(nn.Module):
    """Two 3x3 convolutions with a ReLU between and an identity (or 1x1) shortcut."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.conv1 = _conv3(cin, cout)
        self.conv2 = _conv3(cout, cout)
        self.shortcut = nn.Identity() if cin == cout else nn.Conv2d(cin, cout, 1, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv2(F.relu(self.conv1(x)))
        return F.relu(out + self.shortcut(x))


def _mlp(cin: int, hidden: int, cout: int) -> nn.Sequential:
    return nn.Sequential(
        nn.Linear(cin, hidden, bias=False),
        nn.ReLU(),
        nn.Linear(hidden, cout, bias=False),
        nn.ReLU(),
    )


def _broadcast(features: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """(B, C) features tiled over the spatial size of ``like`` (B, _, H, W)."""
    return features[:, :, None, None].expand(-1, -1, like.shape[2], like.shape[3])


def _up(x: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    return F.interpolate(x, size=like.shape[2:], mode="bilinear", align_corners=False)


class QNetwork(nn.Module):
    """UNet Q-network; ``width`` multiplies every channel count (rounded, at least 4)."""

    def __init__(self, state_size: int, width: float = 1.0) -> None:
        super().__init__()
        if state_size < 1:
            raise ValueError(f"state_size must be >= 1, got {state_size}")
        if width <= 0:
            raise ValueError(f"width must be > 0, got {width}")
        self.state_size = state_size
        self.width = width

        def c(n: int) -> int:
            return max(4, round(n * width))

        c32, c64, c128, c256, c512 = c(32), c(64), c(128), c(256), c(512)
        sg_in = 2 * state_size
        self.stem = _conv3(1, c32)
        self.enc1 = ResidualBlock(c32, c32)
        self.enc2 = ResidualBlock(c32, c64)
        self.enc3 = ResidualBlock(c64, c128)
        self.goal_mlp = _mlp(sg_in, c256, c32)
        self.enc4 = ResidualBlock(c128 + c32, c256)
        self.enc5 = ResidualBlock(c256, c512)

        self.hand_stem = _conv3(1, c32, padding=0)
        self.hand1 = ResidualBlock(c32, c32)
        self.hand2 = ResidualBlock(c32, c64)
        self.hand3 = ResidualBlock(c64, c256)
        self.hand_goal_mlp = _mlp(sg_in, c256, c64)

        self.dec4 = ResidualBlock(c512 + c256 + c64 + c256, c256)
        self.dec3 = ResidualBlock(c256 + c128 + c32, c128)
        self.dec2 = ResidualBlock(c128 + c64, c64)
        self.dec1 = ResidualBlock(c64 + c32, c32)
        self.heads = nn.Conv2d(c32, 2, 1, bias=False)
        self.to(memory_format=torch.channels_last)

    def q_maps(
        self, heightmap: torch.Tensor, in_hand: torch.Tensor, state_goal: torch.Tensor
    ) -> torch.Tensor:
        """Both heads, (B, 2, 90, 90): channel 0 the pick map, channel 1 the place map."""
        self._check_inputs(heightmap, in_hand, state_goal)
        x = (heightmap / HEIGHTMAP_SCALE_M).contiguous(memory_format=torch.channels_last)
        e1 = self.enc1(self.stem(x))  # 90
        e2 = self.enc2(F.max_pool2d(e1, 2))  # 45
        e3 = self.enc3(F.max_pool2d(e2, 2))  # 22
        e3 = torch.cat([e3, _broadcast(self.goal_mlp(state_goal), e3)], dim=1)
        e4 = self.enc4(F.max_pool2d(e3, 2))  # 11
        e5 = self.enc5(F.max_pool2d(e4, 2))  # 5

        h = (in_hand / IN_HAND_SCALE_M).contiguous(memory_format=torch.channels_last)
        h = self.hand1(self.hand_stem(h))  # 22
        h = self.hand2(F.max_pool2d(h, 2))  # 11
        h = self.hand3(F.max_pool2d(h, 2))  # 5
        bottom = torch.cat([e5, h, _broadcast(self.hand_goal_mlp(state_goal), e5)], dim=1)

        d = self.dec4(torch.cat([_up(bottom, e4), e4], dim=1))  # 11
        d = self.dec3(torch.cat([_up(d, e3), e3], dim=1))  # 22
        d = self.dec2(torch.cat([_up(d, e2), e2], dim=1))  # 45
        d = self.dec1(torch.cat([_up(d, e1), e1], dim=1))  # 90
        return self.heads(d)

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


def weights_to_numpy(model: nn.Module) -> dict[str, np.ndarray]:
    """The model's tensors by name as numpy arrays (for publishing weights; no pickling)."""
    return {name: t.detach().cpu().numpy().copy() for name, t in model.state_dict().items()}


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
