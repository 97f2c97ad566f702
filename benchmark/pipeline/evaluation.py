"""Score a network on evaluation streams: one :class:`Measurement` per stream and scene."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenecl.benchmark.evaluate import score_model
from scenecl.benchmark.pipeline.measurement import LABELLED, PRED, PSE, Measurement


@dataclass(frozen=True)
class EvalStream:
    """Frames with ground truth: ``stream`` is ``test`` (a scene's held-out frames) or
    ``pretrain_test`` (generalization); ``eval_scene`` the scene (``pretrain`` for the pool)."""

    stream: str
    eval_scene: str
    images: np.ndarray
    labels: np.ndarray


def evaluate(model, streams: list[EvalStream], *, strategy: str, round: int, selection: str,
             device=None, step: int = 0, cost: dict | None = None) -> list[Measurement]:
    """Accuracy, mIoU, mean class accuracy of ``model`` (through one inference copy) on each
    stream."""
    from scenecl.benchmark.models.inference import as_inference

    net = as_inference(model)  # batch norms folded once for all the streams
    return [
        Measurement(strategy, round, PRED, selection, s.stream, s.eval_scene,
                    score_model(net, s.images, s.labels, device=device).compute(
                        what=f"the {s.stream} frames of {s.eval_scene}"),
                    dict(cost or {}), step)
        for s in streams
    ]  # fmt: skip


def pseudo_label_measurements(pl, *, strategy: str, round: int, scene: str,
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
