"""Batched prediction and scoring of a network on frames."""

from __future__ import annotations

import numpy as np

from scenecl.benchmark.data.datasets import as_tensor, predicted_nyu40, to_image_tensor
from scenecl.benchmark.metrics.confusion import ConfusionMatrix
from scenecl.benchmark.models.inference import as_inference
from scenecl.benchmark.runtime.progress import Progress

CHUNK = 256  # frames predicted per chunk when scoring, bounding memory on large pools


def predict(model, images: np.ndarray, batch_size: int = 16, device=None,
            progress: str | None = None) -> np.ndarray:
    """NYU40 ids (N, H, W) uint8 for uint8 images (N, H, W, 3) (arrays or memmaps).

    Runs an inference copy of ``model`` (eval mode, batch norms folded; the model itself is not
    changed; pass one from :func:`scenecl.benchmark.models.inference.inference_copy` to reuse it)
    under ``torch.inference_mode`` on ``device`` (default: the model's). Sides that are not
    multiples of 32 are padded (edge-replicated) and the logits cropped back.
    """
    import torch
    import torch.nn.functional as F


    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"expected uint8 images (N, H, W, 3), got {images.dtype} {images.shape}")
    device = torch.device(device) if device is not None else next(model.parameters()).device
    net = as_inference(model).to(device)
    n, h, w = images.shape[:3]
    pad_h, pad_w = -h % 32, -w % 32
    out = np.empty((n, h, w), np.uint8)
    starts = range(0, n, batch_size)
    with torch.inference_mode():
        for s in Progress(starts, desc=progress, disable=progress is None, leave=False):
            batch = as_tensor(np.ascontiguousarray(images[s : s + batch_size]))
            x = to_image_tensor(batch.to(device, non_blocking=True))
            if pad_h or pad_w:
                x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
            logits = net(x)[..., :h, :w]
            out[s : s + batch_size] = predicted_nyu40(logits).cpu().numpy()
    return out


def score_model(model, images: np.ndarray, labels: np.ndarray, batch_size: int = 16,
                device=None, progress: str | None = None) -> ConfusionMatrix:
    """Confusion matrix of ``model`` on frames with NYU40 ``labels`` (N, H, W)."""

    net = as_inference(model)
    cm = ConfusionMatrix()
    for s in Progress(range(0, len(images), CHUNK), desc=progress, disable=progress is None,
                  leave=False):
        pred = predict(net, images[s : s + CHUNK], batch_size, device)
        cm.update(pred, np.asarray(labels[s : s + CHUNK]))
    return cm
