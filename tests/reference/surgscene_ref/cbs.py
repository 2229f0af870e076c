"""Curriculum-by-smoothing kernels (SPEC §2.1) and the fixed depthwise convs that hold them.

The kernels are computed in float64 from σ and stored as float32 tensors. The model
never regenerates them when loading (SPEC §2.3); these formulas are only used to write
seeded checkpoints and the kernel tables of the golden file.
"""
import math

import torch
from torch import nn


def _grid_sq_dist_2d(k: int) -> torch.Tensor:
    m = (k - 1) / 2.0
    c = torch.arange(k, dtype=torch.float64) - m
    return c[None, :] ** 2 + c[:, None] ** 2


def _grid_sq_dist_1d(k: int) -> torch.Tensor:
    # the middle row of the 2-D grid: d² = (x - m)²
    m = (k - 1) / 2.0
    return (torch.arange(k, dtype=torch.float64) - m) ** 2


def gaussian_2d(sigma: float, k: int = 3) -> torch.Tensor:
    g = torch.exp(-_grid_sq_dist_2d(k) / (2 * sigma**2))
    return g / g.sum()


def log_2d(sigma: float, k: int = 3) -> torch.Tensor:
    """The paper's eq. (3), then divided by its own (negative) sum: sums to +1."""
    r2 = _grid_sq_dist_2d(k)
    q = -(1.0 / (math.pi * sigma**4)) * (1 - r2 / (2 * sigma**2)) * torch.exp(-r2 / (2 * sigma**2))
    return q / q.sum()


def gaussian_1d(sigma: float, k: int = 3) -> torch.Tensor:
    g = torch.exp(-_grid_sq_dist_1d(k) / (2 * sigma**2))
    return g / g.sum()


def log_1d(sigma: float, k: int = 3) -> torch.Tensor:
    d2 = _grid_sq_dist_1d(k)
    q = -(1.0 / (math.pi * sigma**4)) * (1 - d2 / (2 * sigma**2)) * torch.exp(-d2 / (2 * sigma**2))
    return q / q.sum()


def padding_for(k: int) -> int:
    """SPEC §2.1: 1 for k=3, 2 for k=5, 0 otherwise."""
    return {3: 1, 5: 2}.get(k, 0)


def depthwise_conv2d(channels: int, k: int = 3) -> nn.Conv2d:
    """A fixed depthwise 2-D smoothing conv; weight [C,1,k,k], no bias."""
    conv = nn.Conv2d(channels, channels, k, stride=1, padding=padding_for(k), groups=channels, bias=False)
    conv.weight.requires_grad_(False)
    return conv


def depthwise_conv1d(channels: int, k: int = 3) -> nn.Conv1d:
    """A fixed depthwise 1-D smoothing conv; weight [C,1,k], no bias."""
    conv = nn.Conv1d(channels, channels, k, stride=1, padding=padding_for(k), groups=channels, bias=False)
    conv.weight.requires_grad_(False)
    return conv


@torch.no_grad()
def set_kernel(conv: nn.Module, kernel: torch.Tensor) -> None:
    """Write one kernel pattern into every channel of a depthwise conv."""
    w = conv.weight
    w.copy_(kernel.to(torch.float32).expand_as(w))
