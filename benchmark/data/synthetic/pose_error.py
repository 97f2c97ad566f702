"""Camera pose error as a reconstruction system leaves it (``synthetic.pose_error``).

A frame is rendered from its true pose; the pose its sequence's files record (``pose/<n>.txt``)
is that pose with an error of two parts:

- **drift**, which wanders along the trajectory: a random walk in the distance walked (each
  frame's step adds an independent increment of standard deviation ∝ √step), 0 at the first
  frame as a reconstruction starts its world at the first camera; in position (world frame) and
  in orientation (a rotation vector in the camera frame), each scaled so that its RMS over the
  sequence is the stated size exactly (``drift_cm``, ``drift_deg``; the shape is random);
- **jitter**, independent per frame, of RMS ``jitter_mm`` and ``jitter_deg`` in expectation.

The RMS of the drift is an absolute trajectory error (ATE) without the rigid alignment that
ATE benchmarks apply first; the aligned ATE is at most this. A rigid error of the whole
trajectory would change nothing here (the map is built and rendered in the recorded frame):
only the error between frames matters, and a drift that starts at 0 is all of that kind.

The four parts draw their numbers in a fixed order whatever the sizes, so settings that differ
in one size share the shape of the others.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class PoseError:
    """Sizes of a sequence's pose error (all 0: the recorded poses are the true ones)."""

    drift_cm: float = 0.0
    drift_deg: float = 0.0
    jitter_mm: float = 0.0
    jitter_deg: float = 0.0

    @property
    def on(self) -> bool:
        return any(v > 0 for v in self.__dict__.values())


def drift(steps: np.ndarray, rng: np.random.Generator, rms: float) -> np.ndarray:
    """(n, 3) random walk in the distance walked: 0 at the first frame, RMS norm ``rms``.
    ``steps``: (n - 1,) distance between consecutive frames."""
    increments = rng.normal(size=(len(steps), 3)) * np.sqrt(steps)[:, None]
    walk = np.concatenate([np.zeros((1, 3)), np.cumsum(increments, axis=0)])
    size = np.sqrt((walk**2).sum(1).mean())
    return walk * (rms / size) if size > 0 else walk


def jitter(n: int, rng: np.random.Generator, rms: float) -> np.ndarray:
    """(n, 3) independent errors whose norm has RMS ``rms`` in expectation."""
    return rng.normal(scale=rms / np.sqrt(3), size=(n, 3))


def recorded_poses(poses: np.ndarray, error: PoseError, rng: np.random.Generator) -> np.ndarray:
    """The camera-to-world poses (n, 4, 4) a reconstruction would record for the true ``poses``."""
    n = len(poses)
    steps = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)
    position = drift(steps, rng, error.drift_cm / 100)
    rotation = drift(steps, rng, np.deg2rad(error.drift_deg))
    position = position + jitter(n, rng, error.jitter_mm / 1000)
    rotation = Rotation.from_rotvec(rotation) * Rotation.from_rotvec(
        jitter(n, rng, np.deg2rad(error.jitter_deg)))
    out = poses.copy()
    out[:, :3, :3] = poses[:, :3, :3] @ rotation.as_matrix()  # about the camera's own axes
    out[:, :3, 3] += position
    return out
