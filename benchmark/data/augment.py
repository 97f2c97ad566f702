"""Joint image/label augmentation of a batch, on whatever device the batch lives.

One call draws per-sample parameters (from a CPU ``torch.Generator`` so results do not depend on
the device) and applies:

- colour jitter: brightness, contrast and saturation factors uniform in [1 − j, 1 + j];
- horizontal flip with probability 0.5;
- random scale s ∈ ``cfg.scale`` and a random crop back to the input size (s < 1 places the
  shrunken image at a random position; the uncovered border is black and its labels are ignored).

Flip, scale and crop are a single affine resampling (bilinear for images, nearest for labels).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from scenecl.benchmark.data.datasets import IGNORE_INDEX


def _uniform(n: int, lo: float, hi: float, generator) -> torch.Tensor:
    return lo + (hi - lo) * torch.rand(n, generator=generator)


def _gray(images: torch.Tensor) -> torch.Tensor:
    w = images.new_tensor([0.299, 0.587, 0.114]).view(1, 3, 1, 1)
    return (images * w).sum(1, keepdim=True)


def color_jitter(images: torch.Tensor, strength: float, generator=None) -> torch.Tensor:
    """Per-sample brightness, contrast and saturation jitter of float images in [0, 1]."""
    n = images.shape[0]
    b, c, s = (
        _uniform(n, 1 - strength, 1 + strength, generator).to(images.device).view(n, 1, 1, 1)
        for _ in range(3)
    )
    x = images * b
    mean = _gray(x).mean((2, 3), keepdim=True)
    x = (x - mean) * c + mean
    gray = _gray(x)
    x = (x - gray) * s + gray
    return x.clamp_(0.0, 1.0)


def _affine(n: int, scale: tuple[float, float], hflip: bool, generator) -> torch.Tensor:
    """(n, 2, 3) maps from output to input coordinates in [-1, 1]."""
    s = _uniform(n, *scale, generator)
    # the crop window (s >= 1) or the shrunken image (s < 1) may move by up to |1 - 1/s|
    reach = (1 - 1 / s).abs()
    tx = (2 * torch.rand(n, generator=generator) - 1) * reach
    ty = (2 * torch.rand(n, generator=generator) - 1) * reach
    flip = torch.where(torch.rand(n, generator=generator) < 0.5, -1.0, 1.0) if hflip else 1.0
    theta = torch.zeros(n, 2, 3)
    theta[:, 0, 0] = flip / s
    theta[:, 1, 1] = 1 / s
    theta[:, 0, 2] = tx
    theta[:, 1, 2] = ty
    return theta


def geometric(images: torch.Tensor, labels: torch.Tensor, theta: torch.Tensor):
    """Resample images (bilinear) and class-index labels (nearest, outside → ignore)."""
    grid = F.affine_grid(theta.to(images), list(images.shape), align_corners=False)
    images = F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros",
                           align_corners=False)
    # shift labels so that the zero padding outside the image reads back as IGNORE_INDEX
    shifted = (labels - IGNORE_INDEX).unsqueeze(1).to(grid.dtype)
    labels = F.grid_sample(shifted, grid, mode="nearest", padding_mode="zeros",
                           align_corners=False)
    return images, labels.squeeze(1).round_().long() + IGNORE_INDEX


def augment(images: torch.Tensor, labels: torch.Tensor, cfg, generator=None):
    """Augment a batch: images float (B, 3, H, W) in [0, 1], labels long (B, H, W) class indices
    with ``IGNORE_INDEX``; ``cfg`` is an :class:`scenecl.benchmark.config.AugmentConfig`. Returns
    new tensors of the same shapes on the same device. ``generator``: a CPU ``torch.Generator``."""
    if images.ndim != 4 or labels.shape != (images.shape[0], *images.shape[2:]):
        raise ValueError(f"expected images B×3×H×W and labels B×H×W, got "
                         f"{tuple(images.shape)} and {tuple(labels.shape)}")
    if cfg.color_jitter > 0:
        images = color_jitter(images, cfg.color_jitter, generator)
    if cfg.hflip or tuple(cfg.scale) != (1.0, 1.0):
        theta = _affine(images.shape[0], tuple(cfg.scale), cfg.hflip, generator)
        images, labels = geometric(images, labels, theta)
    return images, labels
