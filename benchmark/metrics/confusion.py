"""Segmentation scores from a confusion matrix over NYU40 ids (no torch needed).

Inputs are NYU40 ids: 0 in the target = unlabeled (ignored); 0 in the prediction = undefined
(e.g. a pseudo-label the map could not render), which counts as wrong unless
``ignore_undefined=True`` excludes those pixels. Arrays may be numpy arrays or torch tensors; for
tensors the counting runs on the tensor's device and only the small matrix is copied back.

Scoring nothing: :meth:`ConfusionMatrix.compute` returns 0.0 scores over zero pixels (what a
metric of a batch without labelled pixels needs); where a user asked for the scores (``scenecl
evaluate``, a table cell), pass ``what=`` and zero scored pixels raise
:class:`NothingToScoreError` naming it instead.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field

import numpy as np

from scenecl.benchmark.errors import UserError
from scenecl.mapping.nyu40 import NUM_CLASSES


class NothingToScoreError(UserError):
    """Scores were asked for over zero labelled (or, ignoring undefined predictions, zero
    scored) pixels."""


def _is_tensor(x) -> bool:
    torch = sys.modules.get("torch")  # only present if the caller already uses torch
    return torch is not None and isinstance(x, torch.Tensor)


def _pair_counts(pred, target, n: int) -> np.ndarray:
    """Counts of (target, pred) id pairs, flattened: index = target * n + pred."""
    if _is_tensor(pred) or _is_tensor(target):
        import torch

        device = pred.device if _is_tensor(pred) else target.device
        p = torch.as_tensor(pred, device=device).reshape(-1).long()
        t = torch.as_tensor(target, device=device).reshape(-1).long()
        if p.numel():
            lo_p, lo_t, hi_p, hi_t = torch.stack([p.min(), t.min(), p.max(), t.max()]).tolist()
            _check_range(min(lo_p, lo_t), max(hi_p, hi_t), n)  # one device sync
        return torch.bincount(t * n + p, minlength=n * n).cpu().numpy()
    p = np.asarray(pred).reshape(-1)
    t = np.asarray(target).reshape(-1)
    if p.size:
        _check_range(min(p.min(), t.min()), max(p.max(), t.max()), n)
    return np.bincount(t.astype(np.int64) * n + p, minlength=n * n)


def _check_range(lo, hi, n: int) -> None:
    if lo < 0 or hi >= n:
        raise ValueError(
            f"labels must be NYU40 ids in 0..{n - 1} (0 = unlabeled/undefined); got values in "
            f"{int(lo)}..{int(hi)}. Network class indices are id - 1: add 1 before scoring"
        )


@dataclass
class ConfusionMatrix:
    """Pixel counts ``mat[target_id, pred_id]`` over ids 0..num_classes (row/column 0 kept)."""

    num_classes: int = NUM_CLASSES
    mat: np.ndarray = field(default=None, repr=False)  # type: ignore[arg-type]

    def __post_init__(self):
        n = self.num_classes + 1
        if self.mat is None:
            self.mat = np.zeros((n, n), np.int64)
        elif self.mat.shape != (n, n):
            raise ValueError(f"confusion matrix must be {n}x{n}, got {self.mat.shape}")

    def update(self, pred, target) -> ConfusionMatrix:
        """Add a batch of predicted and ground-truth ids (same shape, any layout)."""
        if tuple(pred.shape) != tuple(target.shape):
            raise ValueError(
                f"prediction shape {tuple(pred.shape)} != target shape {tuple(target.shape)}"
            )
        n = self.num_classes + 1
        self.mat += _pair_counts(pred, target, n).reshape(n, n)
        return self

    def merge(self, other: ConfusionMatrix) -> ConfusionMatrix:
        if other.num_classes != self.num_classes:
            raise ValueError("cannot merge confusion matrices of different class counts")
        self.mat += other.mat
        return self

    def __add__(self, other: ConfusionMatrix) -> ConfusionMatrix:
        return ConfusionMatrix(self.num_classes, self.mat.copy()).merge(other)

    def reset(self) -> None:
        self.mat[:] = 0

    @property
    def labelled_pixels(self) -> int:
        """Pixels with a ground-truth label (target != 0)."""
        return int(self.mat[1:].sum())

    def scored_pixels(self, ignore_undefined: bool = False) -> int:
        """Pixels the scores count: the labelled ones, less those predicted 0 if ignored."""
        return int(self.mat[1:, 1:].sum() if ignore_undefined else self.mat[1:].sum())

    def compute(self, ignore_undefined: bool = False, what: str | None = None) -> dict:
        """Scores as fractions in [0, 1]; 0.0 where nothing was labelled, unless ``what`` (the
        name of what was scored, for the message) is given: then zero scored pixels raise
        :class:`NothingToScoreError`.

        ``accuracy`` = correct / scored pixels; ``miou`` = mean IoU over classes with at least
        one scored ground-truth pixel; ``per_class_iou`` / ``per_class_accuracy`` keyed by NYU40
        id (only those classes); ``coverage`` = labelled pixels with a defined (non-0)
        prediction / labelled pixels; ``pixels`` = number of scored pixels.
        """
        if what is not None and not self.scored_pixels(ignore_undefined):
            if self.labelled_pixels:
                why = (f"all {self.labelled_pixels} labelled pixels are predicted 0 (undefined) "
                       "and ignore_undefined leaves none; score them without it")
            else:
                why = "no pixel has a ground-truth label (all are 0 = unlabeled)"
            raise NothingToScoreError(f"{what}: nothing to score: {why}")
        labelled = self.mat[1:]  # rows with target != 0
        scored = labelled[:, 1:] if ignore_undefined else labelled
        tp = np.diag(labelled[:, 1:]).astype(np.float64)
        gt = scored.sum(1).astype(np.float64)  # per class, including pred-0 misses if counted
        pred = labelled[:, 1:].sum(0).astype(np.float64)  # predicted as class (labelled pixels)
        total = float(scored.sum())
        union = gt + pred - tp
        present = gt > 0
        iou = np.divide(tp, union, out=np.zeros_like(tp), where=union > 0)
        acc = np.divide(tp, gt, out=np.zeros_like(tp), where=present)
        ids = np.flatnonzero(present) + 1
        n_labelled = float(labelled.sum())
        return {
            "accuracy": float(tp.sum() / total) if total else 0.0,
            "miou": float(iou[present].mean()) if present.any() else 0.0,
            "mean_class_accuracy": float(acc[present].mean()) if present.any() else 0.0,
            "per_class_iou": {int(i): float(iou[i - 1]) for i in ids},
            "per_class_accuracy": {int(i): float(acc[i - 1]) for i in ids},
            "coverage": float(labelled[:, 1:].sum() / n_labelled) if n_labelled else 0.0,
            "pixels": int(total),
        }
