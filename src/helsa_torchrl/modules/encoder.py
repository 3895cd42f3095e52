"""Residual CNN observation encoder shared by both levels (paper III-B.1, III-A), and channel stacking.

Default size: 16 channels, 2 residual blocks, 128 hidden units (~1.4 MMAC per agent), the largest that
leaves room for communication in a 50 ms decision step for 800 agents on a 2-core CPU (measurements in
docs/benchmarks.md, "Measurements behind the code").
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from torch import nn

ObsLike = Mapping[str, torch.Tensor] | TensorDictBase

PRIMITIVE_CHANNELS = 6  # agents, obstacles, 4 heuristic
OPTIONS_CHANNELS = 7  # log1p(N), log1p(T), 4 heuristic, off_map


def stack_primitive_obs(obs: ObsLike) -> torch.Tensor:
    """Float image (..., 6, l, l) = [A, O, H0..H3] from the keys `agents`, `obstacles`, `heuristic`."""
    agents = obs["agents"].unsqueeze(-3)
    obstacles = obs["obstacles"].unsqueeze(-3)
    return torch.cat([agents, obstacles, obs["heuristic"]], dim=-3).float()


def stack_options_obs(obs: ObsLike) -> torch.Tensor:
    """Float image (..., 7, k, k) = [log1p N, log1p T, H~0..H~3, off_map] from the options keys.

    Counts grow with the agent number, so they are log-scaled to keep the inputs near [0, a few].
    """
    counts = torch.stack([obs["agents"], obs["targets"]], dim=-3).float().log1p()
    return torch.cat([counts, obs["heuristic"].float(), obs["off_map"].unsqueeze(-3).float()], dim=-3)


class ResidualBlock(nn.Module):
    """Pre-activation block x + conv(relu(conv(relu(x)))): the skip joins features before and after it."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv2 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv2(torch.relu(self.conv1(torch.relu(x))))


class ResidualEncoder(nn.Module):
    """conv3x3 -> `blocks` residual blocks -> 1x1 conv to 8 channels -> flatten -> Linear(hidden) + ReLU.

    Takes (..., C, H, W) with any leading dims (e.g. batch, agents) and any dtype; returns (..., hidden).
    `view` is the side H = W of the observation (11 = FoV at the lower level, 5 regions at the upper).
    Images run `chunk` at a time in channels-last layout (oneDNN's NHWC convs; smaller, reusable
    allocations), much faster on CPU than one NCHW pass (docs/benchmarks.md).
    """

    def __init__(
        self,
        in_channels: int,
        channels: int = 16,
        blocks: int = 2,
        hidden: int = 128,
        view: int = 11,
        chunk: int = 256,
    ):
        super().__init__()
        self.chunk = chunk
        self.in_channels = in_channels
        self.view = view
        self.hidden = hidden
        self.stem = nn.Conv2d(in_channels, channels, 3, padding=1)
        self.blocks = nn.Sequential(*(ResidualBlock(channels) for _ in range(blocks)))
        self.squeeze = nn.Conv2d(channels, 8, 1)
        self.fc = nn.Linear(8 * view * view, hidden)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        lead = image.shape[:-3]
        flat = image.reshape(-1, *image.shape[-3:])
        if flat.shape[0] <= self.chunk:
            return self._encode(flat).reshape(*lead, self.hidden)
        return torch.cat([self._encode(part) for part in flat.split(self.chunk)]).reshape(*lead, self.hidden)

    def _encode(self, x: torch.Tensor) -> torch.Tensor:
        x = x.float().contiguous(memory_format=torch.channels_last)  # oneDNN's convs are faster in NHWC
        x = self.blocks(self.stem(x))
        x = torch.relu(self.squeeze(torch.relu(x)))
        return torch.relu(self.fc(x.flatten(1)))
