"""2D → 3D → 2D: fuse per-frame labels of a sequence in a semantic map, render it back.

:func:`fuse` is the one fusion loop, used by :func:`label_scene` (a benchmark scene at training
resolution, cached) and by ``scenecl pseudo-label`` (a ScanNet folder at colour resolution).
The map is the backend ``mapping.backend`` names, used through the
:class:`~scenecl.mapping.backend.LabelMapper` protocol only.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from scenecl.benchmark.config import MappingConfig
from scenecl.benchmark.data.cache import fingerprint
from scenecl.benchmark.data.frames import SceneFrames
from scenecl.benchmark.files import file_lock, save_npz_atomic
from scenecl.benchmark.metrics.confusion import ConfusionMatrix
from scenecl.benchmark.runtime.progress import Progress
from scenecl.mapping import apply_fallback, scale_intrinsics
from scenecl.mapping.backend import LabelMapper, build_mapper, class_evidence
from scenecl.mapping.evidence import confidence as evidence_confidence
from scenecl.mapping.evidence import majority_share, mean_confidence

GROUND_TRUTH_SOURCE = "gt"
MULTI_VIEW = 3  # frames that must observe a voxel for it to count as seen from several views


@dataclass
class Observation:
    """One frame to fuse: depth (metres or uint16 mm, as the volume takes it) with its
    intrinsics, the camera-to-world pose, and NYU40 labels with their intrinsics."""

    name: str
    depth: np.ndarray
    K_depth: np.ndarray
    pose: np.ndarray
    labels: np.ndarray
    K_labels: np.ndarray


@dataclass
class Fusion:
    mapper: LabelMapper
    fused: list[str] = field(default_factory=list)  # frames that added evidence
    empty: list[str] = field(default_factory=list)  # frames without usable depth
    integrate_ms: list[float] = field(default_factory=list)


def fuse(observations: Iterable[Observation], mapping: MappingConfig, desc: str | None = None,
         progress: bool = True, total: int | None = None) -> Fusion:
    """Integrate every observation into a new map of the ``mapping.backend``."""
    out = Fusion(build_mapper(mapping))

    def add(ob: Observation) -> None:
        t0 = time.perf_counter()
        ok = out.mapper.integrate(ob.depth, ob.K_depth, ob.pose, ob.labels, ob.K_labels)
        out.integrate_ms.append((time.perf_counter() - t0) * 1e3)
        (out.fused if ok else out.empty).append(ob.name)

    frames = iter(observations)
    first = next(frames, None)
    if first is None:
        return out
    # before the bar: the first frame compiles the fusion's loops (numba) in a fresh process,
    # seconds that made the bar's first ETA minutes
    add(first)
    for ob in Progress(frames, desc=desc, total=total, initial=1, leave=False,
                       disable=not progress):
        add(ob)
    return out


@dataclass
class PseudoLabels:
    """Pseudo-labels of one scene from one label source (a network, or ground truth)."""

    scene: str
    source: str  # weights hash of the labelling network, or "gt"
    adapt: np.ndarray  # (N, H, W) uint8 NYU40 after fallback: the training targets
    test: np.ndarray  # rendered at the test poses from the adaptation-frame map
    confidence: np.ndarray  # (N, H, W) float16 rendered voxel confidence at adaptation poses
    voxel_confidence: np.ndarray  # (V,) float16 confidence of every labelled voxel
    scores: dict  # {"adapt": metrics, "test": metrics}; metrics vs ground truth
    summary: dict  # mapping statistics (frames, voxels, map bytes, mean confidence)
    # Why the pseudo-labels score as they do (shares in [0, 1], None where nothing to count):
    # "map": majority_share, multi_view_share of the labelled voxels; per split ("adapt",
    # "test"): mapped_share, mapped_accuracy (:func:`mapped_pixels`), and with a network
    # corrected, broken (:func:`correction`);
    # "pred" (a network only): its own metrics per split.
    diagnostics: dict = field(default_factory=dict)


def _score(pred: np.ndarray, gt: np.ndarray, what: str) -> dict:
    cm = ConfusionMatrix()
    cm.update(pred, gt)
    return cm.compute(what=what)


def _share(part: float | np.integer, whole: float | np.integer) -> float | None:
    return float(part) / float(whole) if whole else None


def correction(pred: np.ndarray, pseudo: np.ndarray, gt: np.ndarray) -> dict:
    """Of the labelled pixels (``gt > 0``) the network gets wrong, the share the pseudo-labels
    get right (``corrected``); of those it gets right, the share the pseudo-labels give another
    class (``broken``; an undefined pseudo-label, 0, trains nothing and breaks nothing)."""
    labelled = gt > 0
    right = (pred == gt) & labelled
    wrong = labelled & ~right
    pse_right = pseudo == gt
    return {
        "corrected": _share(np.count_nonzero(wrong & pse_right), np.count_nonzero(wrong)),
        "broken": _share(np.count_nonzero(right & ~pse_right & (pseudo > 0)),
                         np.count_nonzero(right)),
    }


def mapped_pixels(rendered: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """Of the labelled pixels (``gt > 0``): those the map defined (``rendered > 0``, before any
    fallback fills the rest) and, of those, the right ones; ``[mapped, right]``."""
    mapped = (rendered > 0) & (gt > 0)
    return np.array([np.count_nonzero(mapped), np.count_nonzero(mapped & (rendered == gt))])


def _diagnostics(frames: SceneFrames, pseudo: dict, pred: dict | None, mapped: dict,
                 views: dict) -> dict:
    """:attr:`PseudoLabels.diagnostics` from the per-split pseudo-labels and predictions, the
    sums of :func:`mapped_pixels` (``mapped``) and the voxel sums of the maps (``views``).
    ``mapped_accuracy`` is the accuracy where the map defined a label: the pseudo-labels'
    accuracy less what coverage and the fallback do to it."""
    n = views["voxels"]
    out: dict = {"map": {"majority_share": _share(views["majority"], n),
                         "multi_view_share": _share(views["multi_view"], n)}}
    for split, pse in pseudo.items():
        gt = getattr(frames, split).labels
        out[split] = {"mapped_share": _share(mapped[split][0], np.count_nonzero(gt)),
                      "mapped_accuracy": _share(mapped[split][1], mapped[split][0])}
        if pred is not None:
            out[split] |= correction(pred[split], pse, gt)
    if pred is not None:
        out["pred"] = {split: _score(p, getattr(frames, split).labels,
                                     f"the predictions on the {split} frames of {frames.scene}")
                       for split, p in pred.items()}  # fmt: skip
    return out


def cache_key(frames: SceneFrames, source: str, mapping: MappingConfig,
              size: tuple[int, int]) -> str:
    """Label source, the frames' files (their content: regenerated data in the same place is
    other data), mapping config and size."""
    assert frames.reader is not None  # label_scene's check
    blob = json.dumps([
        source, frames.scene,
        fingerprint(frames.reader, frames.adapt.refs + frames.test.refs, tuple(size)),
        mapping.model_dump(mode="json"), list(size),
    ])  # fmt: skip
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def label_scene(
    frames: SceneFrames,
    predict: Callable[[np.ndarray], np.ndarray] | None,
    mapping: MappingConfig,
    cache_dir: str | Path,
    source: str,
) -> PseudoLabels:
    """Fuse ``predict(images)`` of the scene's adaptation frames (ground truth when ``predict``
    is None) in one map per sequence, as in the paper, and render it at the adaptation and test
    poses. The network's own predictions fill undefined pixels (``mapping.fallback``). Also
    measures why the pseudo-labels score as they do (:attr:`PseudoLabels.diagnostics`).

    ``source`` names the label source (the network's weights hash) in the cache key: the result
    is cached in ``cache_dir`` by (source, frames, mapping config, size)."""
    if frames.reader is None:
        raise ValueError(f"scene {frames.scene}: frames made in memory have no reader to map")
    h, w = frames.adapt.images.shape[1:3]
    size = (h, w)
    path = Path(cache_dir) / f"{frames.scene}-{cache_key(frames, source, mapping, size)}.npz"
    cached = _cached_labels(path, frames.scene, source)
    if cached is not None:
        return cached
    with file_lock(path):  # jobs in parallel (the Ray executor) build each entry once
        cached = _cached_labels(path, frames.scene, source)
        if cached is not None:
            return cached
        return _label_scene(frames, predict, mapping, path, source, size)


def _cached_labels(path: Path, scene: str, source: str) -> PseudoLabels | None:
    if not path.is_file():
        return None
    with np.load(path) as z:
        meta = json.loads(str(z["meta"]))
        if "mapped_accuracy" not in meta.get("diagnostics", {}).get("test", {}):
            return None  # written before these diagnostics: make it again
        arrays = {k: z[k] for k in ("adapt", "test", "confidence", "voxel_confidence")}
    return PseudoLabels(scene, source, **arrays, **meta)


def _label_scene(frames: SceneFrames, predict: Callable[[np.ndarray], np.ndarray] | None,
                 mapping: MappingConfig, path: Path, source: str,
                 size: tuple[int, int]) -> PseudoLabels:
    assert frames.reader is not None  # label_scene's check
    gt_mode = predict is None
    fused = frames.adapt.labels if predict is None else predict(frames.adapt.images)
    test_pred = None if predict is None else predict(frames.test.images)
    fallback = "ignore" if gt_mode else mapping.fallback
    adapt = np.zeros_like(frames.adapt.labels)
    test = np.zeros_like(frames.test.labels)
    confidence = np.zeros(adapt.shape, np.float16)
    voxel_confidence = []
    summary: dict[str, Any] = {"sequences": {}, "voxels": 0, "map_bytes": 0,
                               "frames_integrated": 0}
    mapped = {"adapt": np.zeros(2, np.int64), "test": np.zeros(2, np.int64)}  # mapped_pixels
    views = {"voxels": 0, "majority": 0.0, "multi_view": 0}  # sums over the maps' voxels
    for seq in sorted({r.scene_dir for r in frames.adapt.refs}):
        scene = frames.reader.sequence(seq)
        k_label = scale_intrinsics(scene.intrinsic_color, scene.color_size, size)
        idx = [i for i, r in enumerate(frames.adapt.refs) if r.scene_dir == seq]
        fusion = fuse(
            (Observation(frames.adapt.refs[i].name, scene.depth(frames.adapt.refs[i].name),
                         scene.intrinsic_depth, frames.adapt.poses[i], fused[i], k_label)
             for i in idx),
            mapping, desc=f"mapping {scene.name}", total=len(idx),
        )  # fmt: skip
        mapper = fusion.mapper
        summary["frames_integrated"] += len(fusion.fused)
        mapper.finish()
        for split, out, pred, conf_out in (
            ("adapt", adapt, fused, confidence),
            ("test", test, test_pred, None),
        ):
            arrays = getattr(frames, split)
            for i, r in enumerate(arrays.refs):
                if r.scene_dir != seq:
                    continue
                lab, conf = mapper.render(arrays.poses[i], k_label, size)
                mapped[split] += mapped_pixels(lab, arrays.labels[i])
                out[i] = lab if pred is None else apply_fallback(lab, pred[i], fallback)
                if conf_out is not None:
                    conf_out[i] = conf
        counts, seen = class_evidence(mapper)
        voxel_confidence.append(evidence_confidence(counts, mapping.measurement_prob))
        views["voxels"] += len(counts)
        views["majority"] += float(majority_share(counts).sum(dtype=np.float64))
        views["multi_view"] += int(np.count_nonzero(seen >= MULTI_VIEW))
        summary["voxels"] += len(counts)
        summary["map_bytes"] += mapper.memory_bytes()
        summary["sequences"][scene.name] = {
            "voxels": len(counts),
            "mean_confidence": mean_confidence(counts, mapping.measurement_prob),
        }
    scores = {split: _score(out, getattr(frames, split).labels,
                            f"the pseudo-labels of the {split} frames of {frames.scene}")
              for split, out in (("adapt", adapt), ("test", test))}
    diagnostics = _diagnostics(frames, {"adapt": adapt, "test": test},
                               None if gt_mode else {"adapt": fused, "test": test_pred},
                               mapped, views)  # fmt: skip
    voxel_confidence = np.concatenate(voxel_confidence).astype(np.float16)
    meta = json.dumps({"scores": scores, "summary": summary, "diagnostics": diagnostics})
    save_npz_atomic(
        path, adapt=adapt, test=test, confidence=confidence, voxel_confidence=voxel_confidence,
        meta=meta,
    )  # fmt: skip
    # from the saved meta: a cached result is the same (JSON keys are strings)
    return PseudoLabels(frames.scene, source, adapt, test, confidence, voxel_confidence,
                        **json.loads(meta))
