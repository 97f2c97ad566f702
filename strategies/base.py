"""What every adaptation strategy shares: the paper's training recipe as Avalanche plugins.

- SGD (momentum, weight decay from the config), cross-entropy with label 0 ignored;
- a 1cycle learning-rate schedule rebuilt for every experience (experiences differ in length,
  so Avalanche's ``LRSchedulerPlugin`` with one schedule does not fit);
- the same joint image/label augmentation on every sample of a mini-batch (pseudo-labelled and
  replayed alike).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

import psutil
import torch
from avalanche.core import SupervisedPlugin
from avalanche.training.templates import SupervisedTemplate

from scenecl.benchmark.config import AdaptConfig, AugmentConfig, Config
from scenecl.benchmark.data.augment import augment
from scenecl.benchmark.data.datasets import IGNORE_INDEX
from scenecl.benchmark.metrics.plugin import default_evaluator


@dataclass
class StrategyContext:
    """Everything a strategy factory may need besides the model."""

    cfg: Config
    device: torch.device
    seed: int
    evaluator: Any = None  # avalanche EvaluationPlugin (default: dense segmentation metrics)
    plugins: list = field(default_factory=list)  # extra plugins (loggers, cost meters, selection)
    memory: Any = None  # AvalancheDataset of replay samples (pre-training frames + GT)
    pretrain_data: Any = None  # AvalancheDataset of pre-training frames, for priming regularisers
    # the pre-trained network's weights (CoTTA's restore); None: the network starts from them
    source_state: dict | None = None

    @property
    def adapt(self) -> AdaptConfig:
        return self.cfg.adapt


def criterion() -> torch.nn.Module:
    return torch.nn.CrossEntropyLoss(ignore_index=IGNORE_INDEX)


def sgd(params: Iterable[torch.nn.Parameter] | Iterable[dict[str, Any]],
        adapt: AdaptConfig) -> torch.optim.SGD:
    return torch.optim.SGD(
        params, lr=adapt.lr_start, momentum=adapt.momentum, weight_decay=adapt.weight_decay
    )


class OneCycleSchedule(SupervisedPlugin):
    """Per experience: linear warm-up lr_start → lr_max over ``warmup_fraction`` of the steps,
    then linear decay to lr_end (the paper's 1cycle: 1e-6 → 0.05 in 5 epochs → 1e-3 at 50).

    Param groups keep their relative scale (e.g. URMA's auxiliary decoders at 10× lr)."""

    def __init__(self, adapt: AdaptConfig):
        super().__init__()
        self.adapt = adapt
        self.scheduler: torch.optim.lr_scheduler.LambdaLR | None = None

    def lr_factor(self, step: int, total: int) -> float:
        """Learning rate at ``step`` of ``total``, relative to lr_max."""
        a = self.adapt
        warm = max(1, int(round(total * a.warmup_fraction)))
        if step < warm:
            lr = a.lr_start + (a.lr_max - a.lr_start) * step / warm
        else:
            frac = (step - warm) / max(1, total - 1 - warm)
            lr = a.lr_max + (a.lr_end - a.lr_max) * min(1.0, frac)
        return lr / a.lr_max

    def before_training_exp(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        total = max(1, strategy.train_epochs * len(strategy.dataloader))
        opt = strategy.optimizer
        for g in opt.param_groups:
            g.setdefault("lr_scale", g.get("lr_scale", 1.0))
            g["initial_lr"] = self.adapt.lr_max * g["lr_scale"]
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            opt, lambda step: self.lr_factor(step, total)
        )

    def after_update(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        assert self.scheduler is not None, "an update outside a training experience"
        self.scheduler.step()

    def after_training_exp(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        self.scheduler = None


class Augmentation(SupervisedPlugin):
    """Joint augmentation of the whole training mini-batch, on its device, seeded."""

    def __init__(self, aug: AugmentConfig, seed: int):
        super().__init__()
        self.aug = aug
        self.seed = seed
        self.generator: torch.Generator | None = None

    def before_training_exp(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        # a CPU generator: the draws do not depend on the device
        self.generator = torch.Generator().manual_seed(self.seed)

    def before_forward(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        if not strategy.is_training:
            return
        x, y = strategy.mbatch[0], strategy.mbatch[1]
        strategy.mbatch[0], strategy.mbatch[1] = augment(x, y, self.aug, self.generator)


class RecipeTemplate(SupervisedTemplate):
    """Avalanche's SupervisedTemplate that trains on full batches by default: replay mixes an
    exact new:memory ratio only in full batches (``ReplayDataLoader``)."""

    def train(self, experiences: Any, eval_streams: Any = None, **kwargs: Any) -> Any:
        kwargs.setdefault("drop_last", True)
        return super().train(experiences, eval_streams, **kwargs)


def recipe_kwargs(model: torch.nn.Module, ctx: StrategyContext) -> dict:
    """The shared training recipe as keyword arguments of an Avalanche template (plugins
    apart: see :func:`recipe_plugins`)."""
    a = ctx.adapt
    return dict(
        model=model,
        optimizer=sgd(model.parameters(), a),
        criterion=criterion(),
        train_mb_size=a.batch_size,
        train_epochs=a.epochs,
        eval_mb_size=2 * a.batch_size,
        device=ctx.device,
        evaluator=ctx.evaluator if ctx.evaluator is not None else default_evaluator(),
    )


def recipe_plugins(ctx: StrategyContext) -> list:
    """The shared recipe (schedule + augmentation) plus the run's loggers and meters."""
    return [OneCycleSchedule(ctx.adapt), Augmentation(ctx.adapt.augment, ctx.seed), *ctx.plugins]


class CostMeter(SupervisedPlugin):
    """Cost accounting of a training run: gradient steps, samples seen, peak resident memory."""

    def __init__(self) -> None:
        super().__init__()
        self.steps = 0
        self.samples = 0
        self.peak_rss = 0
        self._process = psutil.Process()

    def after_update(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        self.steps += 1
        self.samples += len(strategy.mb_x)
        self.peak_rss = max(self.peak_rss, self._process.memory_info().rss)
