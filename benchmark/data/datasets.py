"""Torch datasets over decoded frame arrays, and the one label ↔ training-target conversion.

Training targets are network class indices: ``class = NYU40 id − 1`` (0..39), and unlabeled /
undefined pixels (id 0) become :data:`IGNORE_INDEX` (−1), the ``ignore_index`` of every loss.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

IGNORE_INDEX = -1


def as_tensor(a) -> torch.Tensor:
    """A tensor sharing memory with ``a`` where possible (read-only memmaps are copied)."""
    if isinstance(a, torch.Tensor):
        return a
    a = np.asarray(a)
    return torch.from_numpy(a if a.flags.writeable else a.copy())


def to_target(labels) -> torch.Tensor:
    """NYU40 ids (uint8 array or tensor, 0 = unlabeled) → long class indices, −1 = ignore."""
    return as_tensor(labels).long() - 1


def to_nyu40(classes: torch.Tensor) -> torch.Tensor:
    """Class indices (−1 = ignore/undefined) → NYU40 ids as uint8 (0 = unlabeled/undefined)."""
    return (classes + 1).clamp_(min=0).to(torch.uint8)


def predicted_nyu40(logits: torch.Tensor) -> torch.Tensor:
    """NYU40 ids (uint8) of the most likely class of logits (B, C, H, W). ``max(1)``, not
    ``argmax(1)``: on CPU, argmax over the class dim of NCHW logits is 3× slower (35 vs 11 ms for
    8×40×128×160), while max is fast in either memory format."""
    return to_nyu40(logits.max(1).indices)


def to_image_tensor(images) -> torch.Tensor:
    """uint8 H×W×3 (or N×H×W×3) → float C×H×W (N×C×H×W) in [0, 1]."""
    return as_tensor(images).movedim(-1, -3).float().div_(255.0)


class SegmentationDataset(Dataset):
    """``(image float 3×H×W in [0, 1], target long H×W)`` pairs from uint8 arrays.

    ``images`` (N, H, W, 3) and ``labels`` (N, H, W) NYU40 ids, e.g. a
    :class:`scenecl.benchmark.data.cache.FrameArrays` (memory-mapped arrays are read lazily per
    item).
    """

    def __init__(self, images: np.ndarray, labels: np.ndarray):
        if len(images) != len(labels) or images.shape[1:3] != labels.shape[1:3]:
            raise ValueError(
                f"images {images.shape} and labels {labels.shape} must have matching N, H, W"
            )
        self.images = images
        self.labels = labels

    @classmethod
    def from_frames(cls, frames) -> SegmentationDataset:
        return cls(frames.images, frames.labels)

    def __len__(self) -> int:
        return len(self.images)

    def __getitem__(self, i: int):
        return to_image_tensor(self.images[i]), to_target(self.labels[i])
