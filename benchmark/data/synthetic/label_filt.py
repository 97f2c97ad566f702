"""Unlabelled pixels in the written 2D labels, as ScanNet's ``label-filt`` has them
(``synthetic.label_filt``).

ScanNet's 2D labels are its annotated 3D segments rendered into each frame; pixels the
annotation did not reach are 0. Two kinds are made here, in every scene (pre-training rooms
too, as all of ScanNet's labels are of this kind):

- a **band along object boundaries**: a pixel with another object (or no surface) within
  ``boundary_px`` pixels is unlabelled. ``boundary_px`` is counted at ScanNet's colour
  resolution (:data:`SCANNET_COLOR_WIDTH` pixels wide) and scaled to the written width, at
  least 1 pixel when on;
- **unannotated objects and surfaces**: each object of the room (walls and floor included) is
  left out of a sequence's annotation with probability ``unannotated``, all its pixels 0.

Only the written labels change: the frame is rendered as before, and objects the room already
leaves unannotated stay so. Label 0 is "unknown", never a class: losses, scores and the map's
fusion ignore it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import grey_dilation, grey_erosion

SCANNET_COLOR_WIDTH = 1296  # pixels; ScanNet's colour frames are 1296 × 968


@dataclass(frozen=True)
class LabelFilt:
    """Sizes of a sequence's unlabelled pixels (all 0: every annotated surface is labelled)."""

    boundary_px: float = 0.0
    unannotated: float = 0.0

    @property
    def on(self) -> bool:
        return self.boundary_px > 0 or self.unannotated > 0

    def band_radius(self, width: int) -> int:
        """``boundary_px`` at a label image ``width`` pixels wide."""
        if self.boundary_px <= 0:
            return 0
        return max(1, int(round(self.boundary_px * width / SCANNET_COLOR_WIDTH)))


def unannotated_objects(objects: int, share: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of the objects a sequence's annotation leaves out (one draw per object)."""
    return np.flatnonzero(rng.random(objects) < share)


def _disk(radius: int) -> np.ndarray:
    y, x = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    return x * x + y * y <= radius * radius


def filtered_labels(label: np.ndarray, instance: np.ndarray, radius: int,
                    left_out: np.ndarray) -> np.ndarray:
    """``label`` (H, W) with 0 within ``radius`` pixels of a boundary between two objects of
    ``instance`` (H, W; the object index of each pixel, -1 = no surface) and on the objects
    ``left_out``."""
    out = label.copy()
    if radius > 0:
        disk = _disk(radius)
        nearest_other = grey_dilation(instance, footprint=disk, mode="nearest") != grey_erosion(
            instance, footprint=disk, mode="nearest")
        out[nearest_other] = 0
    if len(left_out):
        out[np.isin(instance, left_out)] = 0
    return out
