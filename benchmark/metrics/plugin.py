"""Dense segmentation metrics for Avalanche's ``EvaluationPlugin``.

Avalanche's accuracy metric assumes one class per sample; these count pixels instead, through
:class:`scenecl.benchmark.metrics.confusion.ConfusionMatrix`. Contract with the strategy:

- ``strategy.mb_output``: logits (B, C, H, W), class c = NYU40 id c + 1;
- ``strategy.mb_y``: long targets (B, H, W) in the training encoding of
  :func:`scenecl.benchmark.data.datasets.to_target` (class index, ``IGNORE_INDEX`` = −1 =
  unlabeled, ignored).

``EvaluationPlugin(*segmentation_metrics(experience=True, stream=True))`` emits, per evaluation
experience and per stream, ``Acc_Exp`` / ``mIoU_Exp`` and ``Acc_Stream`` / ``mIoU_Stream``
(full names like ``mIoU_Exp/eval_phase/test_stream/Task000/Exp000``), fractions in [0, 1].
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from avalanche.evaluation import GenericPluginMetric

from scenecl.benchmark.data.datasets import predicted_nyu40, to_nyu40
from scenecl.benchmark.metrics.confusion import ConfusionMatrix
from scenecl.mapping.nyu40 import NUM_CLASSES

if TYPE_CHECKING:
    import torch


SCORES = {"accuracy": "Acc", "miou": "mIoU", "mean_class_accuracy": "mAcc"}
GRANULARITY = {  # name suffix: (reset_at, emit_at, mode)
    "MB": ("iteration", "iteration", "train"),
    "Epoch": ("epoch", "epoch", "train"),
    "Exp": ("experience", "experience", "eval"),
    "Stream": ("stream", "stream", "eval"),
}


class ConfusionMetric:
    """Avalanche standalone metric (``update`` / ``result`` / ``reset``) over logits/targets."""

    def __init__(self, score: str, num_classes: int = NUM_CLASSES):
        self.score = score
        self.cm = ConfusionMatrix(num_classes)

    def update(self, logits, targets) -> None:
        self.cm.update(predicted_nyu40(logits.detach()), to_nyu40(targets))

    def result(self) -> float:
        return self.cm.compute()[self.score]

    def reset(self) -> None:
        self.cm.reset()


class SegmentationPluginMetric(GenericPluginMetric[float, ConfusionMetric]):
    def __init__(self, score: str = "accuracy", granularity: str = "Exp",
                 num_classes: int = NUM_CLASSES):
        if score not in SCORES or granularity not in GRANULARITY:
            raise ValueError(f"score must be one of {list(SCORES)}, granularity one of "
                             f"{list(GRANULARITY)}; got {score!r}, {granularity!r}")
        reset_at, emit_at, mode = GRANULARITY[granularity]
        super().__init__(ConfusionMetric(score, num_classes), reset_at=reset_at,
                         emit_at=emit_at, mode=mode)
        self._name = f"{SCORES[score]}_{granularity}"

    def update(self, strategy) -> None:
        self._metric.update(strategy.mb_output, strategy.mb_y)

    def __str__(self) -> str:
        return self._name


class DeviceMeanLoss:
    """Avalanche standalone metric: the mean loss per sample, summed where the loss is (in
    float64). Avalanche's ``LossMetric`` turns every step's loss into a Python float, a host
    sync per step on a GPU; this one syncs once, when the result is read (the epoch's end)."""

    _sum: torch.Tensor | None  # float64, on the loss's device; None before the first update
    _patterns: int

    def __init__(self):
        self.reset()

    def update(self, loss, patterns: int) -> None:
        weighted = loss.detach().mean().double() * patterns
        self._sum = weighted if self._sum is None else self._sum + weighted
        self._patterns += patterns

    def result(self) -> float:
        if self._sum is None or not self._patterns:
            return 0.0
        return float(self._sum) / self._patterns

    def reset(self) -> None:
        self._sum, self._patterns = None, 0


class EpochLoss(GenericPluginMetric[float, DeviceMeanLoss]):
    """The training loss averaged over an epoch's samples, under Avalanche's name
    (``Loss_Epoch/train_phase/train_stream/Task000``)."""

    def __init__(self):
        super().__init__(DeviceMeanLoss(), reset_at="epoch", emit_at="epoch", mode="train")

    def update(self, strategy) -> None:
        self._metric.update(strategy.loss, len(strategy.mb_y))

    def __str__(self) -> str:
        return "Loss_Epoch"


def segmentation_metrics(
    *,
    minibatch: bool = False,
    epoch: bool = False,
    experience: bool = False,
    stream: bool = False,
    scores: tuple[str, ...] = ("accuracy", "miou"),
    num_classes: int = NUM_CLASSES,
) -> list[SegmentationPluginMetric]:
    """Plugin metrics for the chosen granularities (train: minibatch, epoch; eval: experience,
    stream), one per score."""
    chosen = [g for g, on in (("MB", minibatch), ("Epoch", epoch), ("Exp", experience),
                              ("Stream", stream)) if on]
    return [SegmentationPluginMetric(s, g, num_classes) for g in chosen for s in scores]


def default_evaluator(loggers=()):
    """The evaluator of every strategy here: mean loss per epoch, pixel accuracy and mIoU per
    evaluation experience and stream. Avalanche's default evaluator (per-sample classification
    accuracy) fails on dense masks: pass this one to a stock strategy."""
    from avalanche.training.plugins import EvaluationPlugin

    return EvaluationPlugin(EpochLoss(),
                            *segmentation_metrics(experience=True, stream=True),
                            loggers=list(loggers))
