"""Continual-learning summaries of an accuracy matrix.

``R[t, i]`` is the score on task (scene) i after training step t (t = 0..T-1). Backward transfer
and forgetting follow Lopez-Paz & Ranzato (2017) and Chaudhry et al. (2018):

- BWT = mean over i < T-1 of ``R[T-1, i] - R[i, i]`` (negative = forgetting);
- forgetting = mean over i < T-1 of ``max_{l < T-1} R[l, i] - R[T-1, i]``.
"""

from __future__ import annotations

import numpy as np


def backward_transfer(R: np.ndarray) -> float:
    R = np.asarray(R, float)
    T = R.shape[0]
    if T < 2:
        return float("nan")
    return float(np.mean([R[T - 1, i] - R[i, i] for i in range(T - 1)]))


def forgetting(R: np.ndarray) -> float:
    R = np.asarray(R, float)
    T = R.shape[0]
    if T < 2:
        return float("nan")
    return float(np.mean([R[: T - 1, i].max() - R[T - 1, i] for i in range(T - 1)]))
