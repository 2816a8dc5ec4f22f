"""Input normalization: per-dimension mean and standard deviation of the training inputs."""

from __future__ import annotations

import torch
from torch import nn


class Normalizer(nn.Module):
    """Standardizes vectors of width ``size``: ``(x - mean) / std``.

    Statistics (the mean and the sample standard deviation) are recomputed
    from all training inputs before each model training (as mbrl-lib does),
    in float64 so large buffers do not lose precision; dims with (near) zero
    spread get std 1 so they pass unscaled.
    """

    EPS = 1e-12

    def __init__(self, size: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(1, size))
        self.register_buffer("std", torch.ones(1, size))

    @torch.no_grad()
    def fit(self, data: torch.Tensor) -> None:
        """data: (N, size)."""
        data64 = data.to(torch.float64)
        mean = data64.mean(dim=0, keepdim=True)
        # The sample std (divided by N - 1), as mbrl-lib's Normalizer (torch's default std).
        std = data64.std(dim=0, keepdim=True) if data.shape[0] > 1 else torch.ones_like(mean)
        std = torch.where(std < self.EPS, torch.ones_like(std), std)
        self.mean.copy_(mean.to(self.mean.dtype))
        self.std.copy_(std.to(self.std.dtype))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """(..., size) -> (..., size)."""
        return (x - self.mean) / self.std

    def denormalize(self, z: torch.Tensor) -> torch.Tensor:
        return z * self.std + self.mean
