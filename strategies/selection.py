"""Checkpoint selection after training: the last epoch, or the best epoch on held-out frames.

``oracle-best-epoch`` scores the network after every epoch on the scene's *test* frames (ground
truth) and keeps the best weights: an oracle choice, which the paper grants URMA (best of 10
epochs per scene). Any strategy may declare it in its :class:`StrategySpec.selections`; the
benchmark reports both it and ``last``, so the advantage is visible.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from avalanche.core import SupervisedPlugin
from torch import nn

from scenecl.benchmark.models.prediction import score_model

if TYPE_CHECKING:
    from avalanche.training.templates import SupervisedTemplate


def cpu_state(model: nn.Module) -> dict:
    """A detached CPU copy of the model's weights."""
    return {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}


class BestEpochSelection(SupervisedPlugin):
    """After every training epoch, score the model on ``images``/``labels`` (NYU40 ids) with an
    inference copy (training is untouched) and keep the best weights by pixel accuracy.

    ``epoch_scores``: per epoch of the current experience, ``{"epoch", "accuracy", "miou"}``."""

    def __init__(self, images: np.ndarray, labels: np.ndarray, batch_size: int = 16):
        super().__init__()
        self.images, self.labels = images, labels
        self.batch_size = batch_size
        self.epoch_scores: list[dict] = []
        self.best_epoch: int | None = None
        self.best_state: dict | None = None

    def before_training_exp(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        self.epoch_scores, self.best_epoch, self.best_state = [], None, None

    def after_training_epoch(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        m = score_model(strategy.model, self.images, self.labels, self.batch_size,
                        strategy.device).compute()
        epoch = len(self.epoch_scores) + 1
        self.epoch_scores.append({"epoch": epoch, "accuracy": m["accuracy"], "miou": m["miou"]})
        if self.best_epoch is None or m["accuracy"] > self.epoch_scores[self.best_epoch - 1][
                "accuracy"]:
            self.best_epoch, self.best_state = epoch, cpu_state(strategy.model)
