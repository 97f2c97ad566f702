"""The continual stream: one Avalanche experience per adaptation scene, pseudo-labelled lazily.

``AdaptationScenario`` is a real Avalanche ``CLScenario`` with three streams:

- ``train``: experience k holds scene k's adaptation frames (all sequences) with pseudo-labels as
  targets. It is made when it is *accessed*: the model of that moment predicts the frames, the
  predictions are fused in a :class:`mapping.SemanticVolume`, and the map is rendered back at
  every adaptation pose. So in a sequential run scene k is labelled by the model adapted through
  scene k-1, and a second round labels with the adapted model (2-Pse).
- ``test``: each scene's last-20% frames with ground truth (adaptation accuracy).
- ``pretrain_test``: the pre-training test split with ground truth (generalization).

Pseudo-labels are cached on disk by (model weights hash, scene frames, mapping config).
Targets are class indices (NYU40 id - 1, unlabeled/undefined = -1); samples are ``(x, y, t)``.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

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
from tqdm import tqdm

from benchmark.config import Config
from benchmark.data.cache import FrameArrays, load_frames, open_scene
from benchmark.data.splits import adaptation_split, pretrain_split
from benchmark.datasets import SegmentationDataset
from benchmark.evaluate import predict
from benchmark.metrics import ConfusionMatrix
from mapping import PseudoLabelRenderer, SemanticVolume, apply_fallback, scale_intrinsics
from mapping.evidence import confidence as evidence_confidence

log = logging.getLogger(__name__)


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


def scene_experience(images, labels, scene: str, **info) -> DatasetExperience:
    exp = DatasetExperience(dataset=segmentation_dataset(images, labels))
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


@dataclass
class SceneFrames:
    """A scene's adaptation and test frames at training resolution."""

    scene: str
    adapt: FrameArrays
    test: FrameArrays


@dataclass
class PseudoLabels:
    """Pseudo-labels of one scene from one label source (a model, or ground truth)."""

    scene: str
    source: str  # weights hash, or "gt"
    adapt: np.ndarray  # (N, H, W) uint8 NYU40 after fallback, the training targets
    test: np.ndarray  # rendered at the test poses from the adaptation-frame map
    confidence: np.ndarray  # (N, H, W) float16 rendered voxel confidence at adaptation poses
    voxel_confidence: np.ndarray  # (V,) float16 confidence of every labelled voxel
    scores: dict  # {"adapt": metrics, "test": metrics}; metrics vs ground truth
    summary: dict  # mapping statistics (frames, voxels, map bytes, timings, mean confidence)


def _score(pred: np.ndarray, gt: np.ndarray) -> dict:
    cm = ConfusionMatrix()
    cm.update(pred, gt)
    return cm.compute()


class PseudoLabeller:
    """2D → 3D → 2D: fuse per-frame labels of a scene's adaptation frames into a semantic
    volume (one map per sequence, as in the paper) and render it at adaptation and test poses."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.size = tuple(cfg.data.image_size)
        self.cache_dir = Path(cfg.data.cache_dir) / "pseudo"

    def _key(self, frames: SceneFrames, source: str) -> str:
        blob = json.dumps(
            [
                source,
                frames.scene,
                [[r.scene_dir, r.name] for r in frames.adapt.refs + frames.test.refs],
                self.cfg.mapping.model_dump(mode="json"),
                self.size,
            ]
        )
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def __call__(
        self,
        frames: SceneFrames,
        source: str,
        predict: Callable[[np.ndarray], np.ndarray] | None = None,
    ) -> PseudoLabels:
        """Fuse ``predict(images)`` of the adaptation frames (ground truth when None); the
        model's own predictions fill undefined pixels (``mapping.fallback``), at adaptation and
        at test poses. ``source`` names the label source in the cache key."""
        path = self.cache_dir / f"{frames.scene}-{self._key(frames, source)}.npz"
        if path.is_file():
            with np.load(path) as z:
                arrays = {k: z[k] for k in ("adapt", "test", "confidence", "voxel_confidence")}
                return PseudoLabels(frames.scene, source, **arrays, **json.loads(str(z["meta"])))
        gt_mode = predict is None
        fused = frames.adapt.labels if gt_mode else predict(frames.adapt.images)
        test_pred = None if gt_mode else predict(frames.test.images)
        m = self.cfg.mapping
        fallback = "ignore" if gt_mode else m.fallback
        adapt = np.zeros_like(frames.adapt.labels)
        test = np.zeros_like(frames.test.labels)
        confidence = np.zeros(adapt.shape, np.float16)
        voxel_confidence = []
        summary = {"sequences": {}, "voxels": 0, "map_bytes": 0, "frames_integrated": 0}
        for seq in sorted({r.scene_dir for r in frames.adapt.refs}):
            scene = open_scene(seq)
            k_label = scale_intrinsics(scene.intrinsic_color, scene.color_size, self.size)
            volume = SemanticVolume.from_config(m)
            idx = [i for i, r in enumerate(frames.adapt.refs) if r.scene_dir == seq]
            for i in tqdm(idx, desc=f"mapping {scene.name}", leave=False):
                ok = volume.integrate(
                    scene.depth(frames.adapt.refs[i].name),
                    scene.intrinsic_depth,
                    frames.adapt.poses[i],
                    fused[i],
                    k_label,
                )
                summary["frames_integrated"] += int(ok)
            renderer = PseudoLabelRenderer(volume, min_confidence=m.min_confidence)
            for arrays, out, pred, conf_out in (
                (frames.adapt, adapt, fused, confidence),
                (frames.test, test, test_pred, None),
            ):
                for i, r in enumerate(arrays.refs):
                    if r.scene_dir != seq:
                        continue
                    lab, conf = renderer.render(arrays.poses[i], k_label, self.size)
                    out[i] = lab if pred is None else apply_fallback(lab, pred[i], fallback)
                    if conf_out is not None:
                        conf_out[i] = conf
            _, counts = volume.labelled_voxels()
            voxel_confidence.append(evidence_confidence(counts, m.measurement_prob))
            summary["voxels"] += volume.num_voxels
            summary["map_bytes"] += volume.memory_bytes()
            summary["sequences"][scene.name] = {
                "voxels": volume.num_voxels,
                "mean_confidence": float(volume.mean_confidence()),
            }
        scores = {
            "adapt": _score(adapt, frames.adapt.labels),
            "test": _score(test, frames.test.labels),
        }
        voxel_confidence = np.concatenate(voxel_confidence).astype(np.float16)
        result = PseudoLabels(
            frames.scene, source, adapt, test, confidence, voxel_confidence, scores, summary
        )
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        np.savez_compressed(
            tmp, adapt=adapt, test=test, confidence=confidence, voxel_confidence=voxel_confidence,
            meta=json.dumps({"scores": scores, "summary": summary}),
        )  # fmt: skip
        os.replace(tmp, path)
        return result


class PseudoLabelStream(SequenceCLStream):
    """The lazy train stream: experience k is pseudo-labelled when it is accessed."""

    def __init__(self, scenario: AdaptationScenario):
        self.scenario = scenario
        super().__init__(name="train", benchmark=scenario)

    def _full_length(self) -> int:
        return len(self.scenario.scenes)

    def _make_experience(self, experience_idx: int) -> DatasetExperience:
        s = self.scenario
        frames = s.scene_frames(s.scenes[experience_idx])
        pl = s.pseudo_labels(frames)
        return scene_experience(frames.adapt.images, pl.adapt, frames.scene, pseudo_labels=pl)


class AdaptationScenario(CLScenario):
    """Streams ``train`` (lazy, pseudo-labelled), ``test`` and ``pretrain_test`` (ground truth).

    ``model`` is a callable returning the network to label with at access time, so a strategy
    that trains the model in place labels the next scene with its adapted weights."""

    def __init__(
        self,
        cfg: Config,
        model: Callable[[], torch.nn.Module],
        device: torch.device,
        on_pseudo_labels: Callable[[PseudoLabels], None] | None = None,
    ):
        self.cfg = cfg
        self.scenes = list(cfg.data.scenes)
        self.model = model
        self.device = device
        self.on_pseudo_labels = on_pseudo_labels
        self.labeller = PseudoLabeller(cfg)
        self._frames: dict[str, SceneFrames] = {}
        self._pretrain_test: FrameArrays | None = None
        pretrain = self.pretrain_test()
        streams = [
            PseudoLabelStream(self),
            EagerCLStream(
                "test",
                [
                    scene_experience(f.test.images, f.test.labels, s)
                    for s, f in ((s, self.scene_frames(s)) for s in self.scenes)
                ],
            ),
            EagerCLStream(
                "pretrain_test",
                [scene_experience(pretrain.images, pretrain.labels, "pretrain")],
            ),
        ]
        super().__init__(streams)

    # -- data -----------------------------------------------------------------------------
    def _load(self, refs, desc) -> FrameArrays:
        d = self.cfg.data
        return load_frames(refs, d.image_size, d.cache_dir, d.on_bad_frame, desc)

    def scene_frames(self, scene: str) -> SceneFrames:
        if scene not in self._frames:
            adapt, test = adaptation_split(self.cfg, scene)
            self._frames[scene] = SceneFrames(
                scene, self._load(adapt, f"{scene} adapt"), self._load(test, f"{scene} test")
            )
        return self._frames[scene]

    def pretrain_test(self) -> FrameArrays:
        if self._pretrain_test is None:
            _, test = pretrain_split(self.cfg)
            self._pretrain_test = self._load(test, "pre-training test")
        return self._pretrain_test

    def pretrain_train(self) -> FrameArrays:
        train, _ = pretrain_split(self.cfg)
        return self._load(train, "pre-training train")

    # -- pseudo-labels --------------------------------------------------------------------
    def predict(self, images: np.ndarray, model: torch.nn.Module | None = None) -> np.ndarray:
        model = model if model is not None else self.model()
        return predict(model, images, batch_size=16, device=self.device)

    def pseudo_labels(self, frames: SceneFrames, ground_truth: bool = False) -> PseudoLabels:
        """Pseudo-labels of a scene from the current model (or from ground truth: GT-Pse)."""
        if ground_truth:
            pl = self.labeller(frames, "gt")
        else:
            model = self.model()
            pl = self.labeller(frames, weights_hash(model), lambda x: self.predict(x, model))
        if self.on_pseudo_labels is not None:
            self.on_pseudo_labels(pl)
        return pl
