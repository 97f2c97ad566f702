"""A network's predictions as files: uint8 NYU40 PNGs named like the frames."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from PIL import Image

from scenecl.benchmark.errors import BadFrameError
from scenecl.mapping.nyu40 import NUM_CLASSES


# -- scoring a scene folder -------------------------------------------------------------------
def read_prediction(path: Path, shape: tuple[int, int] | None = None) -> np.ndarray:
    """A uint8 NYU40 id PNG (of ``shape``, when given); anything else is a
    :class:`BadFrameError`."""
    try:
        with Image.open(path) as im:
            mode = im.mode
            arr = np.asarray(im)
    except OSError as e:
        raise BadFrameError(f"{path}: cannot read prediction PNG ({e})") from None
    if arr.ndim != 2 or arr.dtype != np.uint8:
        raise BadFrameError(
            f"{path}: expected a single-channel uint8 PNG of NYU40 ids, got mode {mode} "
            f"{arr.dtype} {arr.shape}; write class ids (0..40), not colours"
        )
    if shape is not None and arr.shape != shape:
        raise BadFrameError(f"{path}: prediction is {arr.shape}, labels are {shape} (h, w)")
    if arr.max(initial=0) > NUM_CLASSES:
        raise BadFrameError(f"{path}: values up to {arr.max()}; NYU40 ids are 0..40")
    return arr
