"""Dueling Q-network of the upper level over the region triad <N, T, H~> (paper III-A).

The encoder is the lower level's residual CNN ("follows the same structure"), on the 7 x k x k image
of `stack_options_obs`; Q = V + A - mean(A) separates a state's value from its subgoals' advantages.
Flat per-agent features that are no image (``came_from``, the one-hot direction of the previous region)
join the encoder's output before the two streams.
"""

from __future__ import annotations

import torch
from torch import nn

from .encoder import OPTIONS_CHANNELS, ResidualEncoder


class DuelingQNet(nn.Module):
    """(..., C, k, k) image -> Q (..., n_actions), through a residual encoder and value/advantage streams.

    `hidden` is the encoder's output width; `stream_hidden` (default: `hidden`) the streams' hidden width;
    `extra` the width of flat features (..., extra) concatenated to the encoding (0: none).
    """

    def __init__(
        self,
        in_channels: int = OPTIONS_CHANNELS,
        view: int = 5,
        n_actions: int = 5,
        hidden: int = 128,
        channels: int = 16,
        blocks: int = 2,
        stream_hidden: int | None = None,
        extra: int = 0,
    ):
        super().__init__()
        self.n_actions = n_actions
        self.extra = extra
        width = hidden if stream_hidden is None else stream_hidden
        self.encoder = ResidualEncoder(in_channels, channels, blocks, hidden, view=view)
        self.value = nn.Sequential(nn.Linear(hidden + extra, width), nn.ReLU(), nn.Linear(width, 1))
        self.advantage = nn.Sequential(
            nn.Linear(hidden + extra, width), nn.ReLU(), nn.Linear(width, n_actions)
        )

    def forward(self, image: torch.Tensor, features: torch.Tensor | None = None) -> torch.Tensor:
        value, advantage = self.streams(image, features)
        return value + advantage - advantage.mean(-1, keepdim=True)

    def streams(
        self, image: torch.Tensor, features: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """State value V (..., 1) and raw advantages A (..., n_actions)."""
        z = self.encoder(image)
        if self.extra:
            if features is None or features.shape[-1] != self.extra:
                got = None if features is None else tuple(features.shape)
                raise ValueError(f"features must have {self.extra} entries in the last dim, got {got}")
            z = torch.cat([z, features.to(z.dtype)], dim=-1)
        return self.value(z), self.advantage(z)
