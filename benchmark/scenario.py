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

import torch
from avalanche.benchmarks.scenarios.dataset_scenario import DatasetExperience
from avalanche.benchmarks.scenarios.generic_scenario import (
    CLScenario,
    EagerCLStream,
    SequenceCLStream,
)

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.datasets import IGNORE_INDEX
from scenecl.benchmark.data.frames import FrameStore
from scenecl.benchmark.pipeline.experience import scene_experience
from scenecl.benchmark.pipeline.job import label_with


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


__all__ = ["AdaptationScenario", "IGNORE_INDEX"]
