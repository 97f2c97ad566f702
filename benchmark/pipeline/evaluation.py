"""Score a network on evaluation streams: one :class:`Measurement` per stream and scene.

Scores are cached by what determines them: the network's weights, the frames (the frame
cache's key), the device kind and torch's thread count (the predictions depend on the threads
a job runs with). The pre-trained network is scored on the pre-training test split in every
reference job, and a rerun scores bit-identical networks again: both read the first result.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from scenecl.benchmark.files import write_json_atomic
from scenecl.benchmark.models.checkpoint import weights_hash
from scenecl.benchmark.models.inference import as_inference
from scenecl.benchmark.models.prediction import score_model
from scenecl.benchmark.pipeline.measurement import LABELLED, PRED, PSE, Measurement

if TYPE_CHECKING:
    import torch
    from torch import nn

    from scenecl.benchmark.pipeline.labelling import PseudoLabels

SCORES_VERSION = "1"  # bump when prediction or scoring changes what the same network scores


@dataclass(frozen=True)
class EvalStream:
    """Frames with ground truth: ``stream`` is ``test`` (a scene's held-out frames) or
    ``pretrain_test`` (generalization); ``eval_scene`` the scene (``pretrain`` for the pool);
    ``frames_key`` the frame cache's key of the frames ("" for frames not from it: not cached)."""

    stream: str
    eval_scene: str
    images: np.ndarray
    labels: np.ndarray
    frames_key: str = ""


def evaluate(model: nn.Module, streams: list[EvalStream], *, strategy: str, round: int,
             selection: str, device: torch.device | None = None, step: int = 0,
             cost: dict | None = None, cache_dir: str | Path | None = None) -> list[Measurement]:
    """Accuracy, mIoU, mean class accuracy of ``model`` (through one inference copy) on each
    stream; with ``cache_dir``, scores of the same network on the same frames are read from
    there (see the module's docstring)."""

    net = None  # one copy with batch norms folded, for all the streams that need it
    source = _source(model, device) if cache_dir is not None else None
    out = []
    for s in streams:
        path = (Path(cache_dir) / f"{_key(source, s)}.json"
                if cache_dir is not None and source is not None and s.frames_key
                else None)  # fmt: skip
        scores = _read_scores(path)
        if scores is None:
            if net is None:
                net = as_inference(model)
            scores = score_model(net, s.images, s.labels, device=device).compute(
                what=f"the {s.stream} frames of {s.eval_scene}")
            if path is not None:
                write_json_atomic(path, scores)
        out.append(Measurement(strategy, round, PRED, selection, s.stream, s.eval_scene,
                               scores, dict(cost or {}), step))
    return out


def _source(model: nn.Module, device: torch.device | None) -> str:
    """What besides the frames determines a network's predictions: weights, device kind,
    threads."""
    import torch


    kind = torch.device(device).type if device is not None else next(model.parameters()).device.type
    return f"{weights_hash(model)}-{kind}-{torch.get_num_threads()}"


def _key(source: str, stream: EvalStream) -> str:
    blob = json.dumps([SCORES_VERSION, source, stream.frames_key])
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def _read_scores(path: Path | None) -> dict | None:
    """A cached score dict as :meth:`ConfusionMatrix.compute` returns it (per-class scores keyed
    by int NYU40 id again); None if absent or unreadable (then it is scored again)."""
    if path is None or not path.is_file():
        return None
    try:
        scores = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return {k: {int(i): x for i, x in v.items()} if isinstance(v, dict) else v
            for k, v in scores.items()}


def pseudo_label_measurements(pl: PseudoLabels, *, strategy: str, round: int, scene: str,
                              cost: dict | None = None) -> list[Measurement]:
    """The scores of pseudo-labels against ground truth, on the test and adaptation frames,
    with their diagnostics (those of the split, and of the map); for a network's labelling
    also the network's own scores on the adaptation frames (a ``pred`` row on that stream)."""
    diag = pl.diagnostics
    ms = [Measurement(strategy, round, PSE, "last", split, scene,
                      {**pl.scores[split], **diag.get("map", {}), **diag.get(split, {})},
                      dict(cost or {})) for split in ("test", "adapt")]  # fmt: skip
    if "pred" in diag:
        ms.append(Measurement(strategy, round, PRED, "last", LABELLED, scene,
                              diag["pred"][LABELLED], dict(cost or {})))
    return ms
