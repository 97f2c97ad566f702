"""The continual stream: one Avalanche experience per adaptation scene, for your own scripts.

``AdaptationScenario(cfg, model)`` is a real Avalanche ``CLScenario`` with three streams:

- ``train``: experience k holds scene k's adaptation frames (all sequences) with pseudo-labels as
  targets: the predictions of a frozen copy of ``model`` (taken when the scenario is made),
  fused in a :class:`~scenecl.mapping.SemanticVolume` and rendered back at every adaptation pose
  (:func:`~scenecl.benchmark.pipeline.labelling.label_scene`, made when the experience is first
  accessed, cached on disk by weights hash, frames and mapping config);
- ``test``: each scene's last-20% frames with ground truth (adaptation accuracy);
- ``pretrain_test``: the pre-training test split with ground truth (generalization).

Targets are class indices (NYU40 id − 1, unlabeled/undefined = :data:`IGNORE_INDEX` = −1):
train with ``CrossEntropyLoss(ignore_index=IGNORE_INDEX)`` and evaluate with
:func:`~scenecl.benchmark.metrics.plugin.default_evaluator`; samples are ``(x, y, t)``.
The benchmark's own runner does not use the scenario's streams: each job labels its scene with
the network it starts from (:mod:`scenecl.benchmark.pipeline.job`).
"""

from __future__ import annotations

import copy
import hashlib

import numpy as np
import torch
from avalanche.benchmarks.scenarios.dataset_scenario import DatasetExperience
from avalanche.benchmarks.scenarios.generic_scenario import (
    CLScenario,
    EagerCLStream,
    SequenceCLStream,
)
from avalanche.benchmarks.utils import DataAttribute
from avalanche.benchmarks.utils.classification_dataset import (
    TaskAwareSupervisedClassificationDataset,
)

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.datasets import IGNORE_INDEX, SegmentationDataset
from scenecl.benchmark.data.frames import FrameStore
from scenecl.benchmark.pipeline.job import label_with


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


def scene_experience(images, labels, scene: str, stream: str = "train",
                     **info) -> DatasetExperience:
    """One scene's frames as an Avalanche experience, in a one-experience stream of its own
    (Avalanche's templates read ``origin_stream``); a scenario's stream resets it."""
    exp = DatasetExperience(dataset=segmentation_dataset(images, labels))
    EagerCLStream(stream, [exp])
    exp.scene = scene
    for k, v in info.items():
        setattr(exp, k, v)
    return exp


def weights_hash(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in model.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


class PseudoLabelStream(SequenceCLStream):
    """The lazy train stream: experience k is pseudo-labelled when it is first accessed."""

    def __init__(self, scenario: AdaptationScenario):
        self.scenario = scenario
        super().__init__(name="train", benchmark=scenario)

    def _full_length(self) -> int:
        return len(self.scenario.scenes)

    def _make_experience(self, experience_idx: int) -> DatasetExperience:
        s = self.scenario
        frames = s.frames.scene(s.scenes[experience_idx])
        pl = label_with(s.cfg, frames, s.labeller, s.device)
        return scene_experience(frames.adapt.images, pl.adapt, frames.scene, pseudo_labels=pl)


class AdaptationScenario(CLScenario):
    """Streams ``train`` (pseudo-labelled by a frozen copy of ``model``), ``test`` and
    ``pretrain_test`` (ground truth). See the module docstring."""

    def __init__(self, cfg: Config, model: torch.nn.Module, device: torch.device | str = "cpu"):
        self.cfg = cfg
        self.scenes = list(cfg.data.scenes)
        self.device = torch.device(device)
        # a copy, not an inference copy: its weights hash names the labels, as in the runner
        self.labeller = copy.deepcopy(model).eval().to(self.device)
        self.frames = FrameStore(cfg)
        pretrain = self.frames.pretrain("test")
        tests = [(s, self.frames.scene(s).test) for s in self.scenes]
        super().__init__([
            PseudoLabelStream(self),
            EagerCLStream("test", [scene_experience(f.images, f.labels, s) for s, f in tests]),
            EagerCLStream("pretrain_test",
                          [scene_experience(pretrain.images, pretrain.labels, "pretrain")]),
        ])  # fmt: skip


__all__ = ["AdaptationScenario", "IGNORE_INDEX", "scene_experience", "segmentation_dataset",
           "weights_hash"]
