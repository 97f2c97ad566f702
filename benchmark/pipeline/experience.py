"""Frames as Avalanche experiences: the datasets the strategies train and are evaluated on."""

from __future__ import annotations

import numpy as np
from avalanche.benchmarks.scenarios.dataset_scenario import DatasetExperience
from avalanche.benchmarks.scenarios.generic_scenario import EagerCLStream
from avalanche.benchmarks.utils import DataAttribute
from avalanche.benchmarks.utils.classification_dataset import (
    TaskAwareSupervisedClassificationDataset,
)

from scenecl.benchmark.data.datasets import SegmentationDataset


def dominant_class(labels: np.ndarray) -> list[int]:
    """Most frequent class index per frame (-1 if none): the per-sample class id some Avalanche
    plugins (LwF) read from ``targets``. The real targets are the dense masks."""
    n = len(labels)
    flat = np.asarray(labels).reshape(n, -1).astype(np.int64)
    keys = flat + 41 * np.arange(n)[:, None]
    counts = np.bincount(keys.ravel(), minlength=41 * n).reshape(n, 41)
    counts[:, 0] = 0
    return [int(c.argmax()) - 1 if c.max() > 0 else -1 for c in counts]


def segmentation_dataset(
    images: np.ndarray, labels: np.ndarray
) -> TaskAwareSupervisedClassificationDataset:
    """An AvalancheDataset of ``(x, y, t)`` with data attributes ``targets`` (dominant class,
    see :func:`dominant_class`) and ``targets_task_labels`` (all 0). Task-aware, because
    Avalanche's LwF reads ``dataset.task_set`` after every experience."""
    n = len(images)
    return TaskAwareSupervisedClassificationDataset(
        [SegmentationDataset(images, labels)],
        data_attributes=[
            DataAttribute(dominant_class(labels), "targets"),
            DataAttribute([0] * n, "targets_task_labels", use_in_getitem=True),
        ],
    )


def scene_experience(images: np.ndarray, labels: np.ndarray, scene: str, stream: str = "train",
                     **info: object) -> DatasetExperience:
    """One scene's frames as an Avalanche experience, in a one-experience stream of its own
    (Avalanche's templates read ``origin_stream``); a scenario's stream resets it."""
    exp = DatasetExperience(dataset=segmentation_dataset(images, labels))
    EagerCLStream(stream, [exp])
    exp.scene = scene
    for k, v in info.items():
        setattr(exp, k, v)
    return exp
