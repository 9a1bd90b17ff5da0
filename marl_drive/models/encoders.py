"""Per-agent encoders: one agent's observation leaves -> one feature vector.

Vector leaves (ego, neighbour features and masks, waypoints, events, an action for a Q
network) are flattened, squashed with symlog (positions and route metres reach the
hundreds) and fed to an MLP. Image leaves (H, W, C) get a small CNN each; integer images
are scaled to [0, 1] by their spec's upper bound. Which is which comes from the spec.
"""

from __future__ import annotations

from dataclasses import dataclass
from math import prod

import torch
from torch import nn


@dataclass(frozen=True)
class Leaf:
    """One input tensor of one agent: its shape without batch or agent dims."""

    shape: tuple[int, ...]
    dtype: torch.dtype
    high: float = 1.0  # scale of integer images

    @property
    def is_image(self) -> bool:
        return len(self.shape) == 3 and self.shape[-1] <= 4 and min(self.shape[:2]) >= 8


def mlp(n_in: int, n_out: int, *, hidden: int, depth: int, activation=nn.Tanh, last_activation=False) -> nn.Sequential:
    layers, width = [], n_in
    for _ in range(depth):
        layers += [nn.Linear(width, hidden), activation()]
        width = hidden
    layers.append(nn.Linear(width, n_out))
    if last_activation:
        layers.append(activation())
    return nn.Sequential(*layers)


def symlog(x: torch.Tensor) -> torch.Tensor:
    """sign(x) log(1 + |x|), as a float tensor. Inputs that need no gradient (observations)
    take one buffer written in place, faster than the separate operations on the CPU."""
    if not x.is_floating_point():
        x = x.float()
    if x.requires_grad:
        return torch.sign(x) * torch.log1p(torch.abs(x))
    return torch.abs(x).log1p_().copysign_(x)


class ImageEncoder(nn.Module):
    """(..., H, W, C) image -> (..., n_out); three strided convolutions."""

    def __init__(self, leaf: Leaf, n_out: int, channels: int = 16):
        super().__init__()
        h, w, c = leaf.shape
        self.scale = 1.0 / leaf.high if not leaf.dtype.is_floating_point else 1.0
        self.conv = nn.Sequential(
            nn.Conv2d(c, channels, 5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(channels, 2 * channels, 5, stride=2, padding=2),
            nn.ReLU(),
            nn.Conv2d(2 * channels, 2 * channels, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Flatten(),
        )
        with torch.no_grad():
            n_flat = self.conv(torch.zeros(1, c, h, w)).shape[-1]
        self.out = nn.Sequential(nn.Linear(n_flat, n_out), nn.ReLU())

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        batch = image.shape[:-3]
        x = image.reshape(-1, *image.shape[-3:]).permute(0, 3, 1, 2).float() * self.scale
        return self.out(self.conv(x)).reshape(*batch, -1)


class ObservationEncoder(nn.Module):
    """One agent's leaves (in the order given) -> (..., n_features)."""

    def __init__(self, leaves: list[Leaf], *, hidden: int = 128, depth: int = 1, cnn_channels: int = 16):
        super().__init__()
        self.leaves = list(leaves)
        self.image_idx = [i for i, leaf in enumerate(self.leaves) if leaf.is_image]
        self.vector_idx = [i for i, leaf in enumerate(self.leaves) if not leaf.is_image]
        self.images = nn.ModuleList(ImageEncoder(self.leaves[i], hidden, cnn_channels) for i in self.image_idx)
        n_vec = sum(prod(self.leaves[i].shape) for i in self.vector_idx)
        self.vector = mlp(n_vec, hidden, hidden=hidden, depth=depth - 1, last_activation=True) if n_vec else None
        self.n_features = hidden * (len(self.images) + (self.vector is not None))

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        parts = []
        if self.vector is not None:
            flat = [_flatten(inputs[i], len(self.leaves[i].shape)).float() for i in self.vector_idx]
            parts.append(self.vector(symlog(torch.cat(flat, -1))))
        parts += [enc(inputs[i]) for enc, i in zip(self.images, self.image_idx, strict=True)]
        return torch.cat(parts, -1) if len(parts) > 1 else parts[0]


def _flatten(x: torch.Tensor, event_dims: int) -> torch.Tensor:
    return x.unsqueeze(-1) if event_dims == 0 else x.flatten(x.ndim - event_dims)
