"""URMA (Teja & Fleuret, CVPR 2021): source-free adaptation by uncertainty reduction.

Written from the paper's description. The network adapts to a scene from its images alone (the
experience's targets are never read), with three terms:

- self-training: cross-entropy of the main prediction against its own argmax, kept only where the
  prediction is *confident for its class*: per class, the pixels whose confidence is in the top
  ``confident_top`` (20%) of that class's confidences in the mini-batch (class-balanced, so rare
  classes keep pseudo-labels too);
- entropy minimisation of the main softmax (mean pixel entropy, weight ``lambda_ent``);
- uncertainty reduction: K auxiliary decoders — copies of the pre-trained classifier head —
  decode Dropout2d-corrupted encoder features, and each is pulled towards the clean main
  prediction, Σ_k MSE(softmax(aux_k), softmax(main).detach()) (weight ``lambda_unc``), both at
  the decoders' output resolution (1/8; upsampled maps would add no information). The
  gradient reaches the encoder through the corrupted path, which makes features robust to
  dropout; the auxiliary decoders train at ``aux_lr_mult`` × the learning rate.

Learning rate: SGD at ``urma.lr`` with polynomial decay per experience (URMA's recipe), not the
1cycle schedule of the pseudo-label strategies: that schedule is defined by ``adapt.lr_*``
(peak 0.05, 50× URMA's rate) and would replace URMA's own learning rate altogether.

The paper benchmarked here reports URMA's best of 10 epochs per scene (an oracle advantage): its
spec declares the ``oracle-best-epoch`` selection (:mod:`scenecl.strategies.selection`), and the
last epoch is reported too. The auxiliary decoders live in the strategy, never in the model: what
is saved and evaluated is a plain network.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING, Any

import torch
import torch.nn.functional as F
from avalanche.core import SupervisedPlugin
from torch import nn

from scenecl.benchmark.config import UrmaConfig
from scenecl.benchmark.data.datasets import IGNORE_INDEX
from scenecl.benchmark.metrics.plugin import default_evaluator
from scenecl.benchmark.models.resize import upsample_logits
from scenecl.strategies.avalanche_compat import plain_criterion
from scenecl.strategies.base import (
    OneCycleSchedule,
    RecipeTemplate,
    StrategyContext,
    criterion,
    recipe_plugins,
    sgd,
)

if TYPE_CHECKING:
    from avalanche.training.templates import SupervisedTemplate


# -- the loss -------------------------------------------------------------------------------
def confident_pseudo_labels(prob: torch.Tensor, top: float) -> torch.Tensor:
    """Class-balanced confident self pseudo-labels from a softmax ``prob`` (B, C, H, W).

    Each pixel gets its argmax class; per class, only the ``round(top × n_c)`` (at least one)
    most confident of that class's n_c pixels in the batch are kept, the others become
    ``IGNORE_INDEX``. One sort by (class, confidence) ranks every pixel within its class: no
    loop over pixels or classes."""
    conf, label = prob.max(1)
    cls, score = label.reshape(-1), conf.reshape(-1)
    # One stable sort by class, then confidence. Confidences are positive float32, whose bit
    # patterns order as their values: class << 32 | bits is an exact int64 key, sorted ~5×
    # faster on the CPU than the float64 key 2·class + confidence (the same order).
    bits = score.float().contiguous().view(torch.int32).long()  # float32 (exact) under autocast
    order = torch.argsort((cls << 32) | bits, stable=True)
    counts = torch.bincount(cls, minlength=prob.shape[1])
    first = torch.cumsum(counts, 0) - counts  # position of each class's block in `order`
    cls_sorted = cls[order]
    rank = torch.arange(cls.numel(), device=cls.device) - first[cls_sorted]  # 0 = least sure
    keep_n = torch.clamp(torch.round(counts.double() * top).long(), min=1)
    keep = torch.empty_like(cls, dtype=torch.bool)
    keep[order] = rank >= (counts - keep_n)[cls_sorted]
    return torch.where(keep.view_as(label), label, torch.full_like(label, IGNORE_INDEX))


def urma_loss_terms(main: torch.Tensor, main_low: torch.Tensor, aux: list[torch.Tensor],
                    top: float) -> dict:
    """The three URMA terms (unweighted): self-training and entropy on the main logits ``main``
    (B, C, H, W); uncertainty between the auxiliary logits ``aux`` and ``main_low``, the main
    logits at the decoders' own resolution (before upsampling; 1/8 for Fast-SCNN).

    Comparing before upsampling compares what the decoders predict: bilinear upsampling of the
    K + 1 maps adds no information, and took most of an URMA step."""
    log_p = F.log_softmax(main, 1)
    p = log_p.exp()
    pseudo = confident_pseudo_labels(p.detach(), top)
    target = F.softmax(main_low, 1).detach()
    return {
        "ce": F.nll_loss(log_p, pseudo, ignore_index=IGNORE_INDEX),  # = cross-entropy of main
        "entropy": -(p * log_p).sum(1).mean(),
        "uncertainty": sum(F.mse_loss(F.softmax(a, 1), target) for a in aux),
    }


# -- the learning-rate schedule ---------------------------------------------------------------
class PolySchedule(SupervisedPlugin):
    """Per experience: lr = base × (1 − step/steps)^power; every param group keeps its
    ``lr_scale`` (the auxiliary decoders' multiplier), as :class:`OneCycleSchedule` does."""

    def __init__(self, lr: float, power: float):
        super().__init__()
        self.lr = lr
        self.power = power
        self.scheduler: torch.optim.lr_scheduler.LambdaLR | None = None

    def before_training_exp(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        total = max(1, strategy.train_epochs * len(strategy.dataloader))
        for g in strategy.optimizer.param_groups:
            g.setdefault("lr_scale", 1.0)
            g["initial_lr"] = self.lr * g["lr_scale"]
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            strategy.optimizer, lambda step: (1.0 - min(step, total) / total) ** self.power
        )

    def after_update(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        assert self.scheduler is not None, "an update outside a training experience"
        self.scheduler.step()

    def after_training_exp(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        self.scheduler = None


# -- the strategy -----------------------------------------------------------------------------
class Urma(RecipeTemplate):
    """URMA on Avalanche's SupervisedTemplate: its own forward (clean main + corrupted auxiliary
    decoders) and criterion (the URMA loss) while training; plain forward and cross-entropy
    against the ground truth in evaluation. ``epoch_losses``: the mean loss terms per epoch of
    the last experience."""

    def __init__(self, *, aux_decoders: nn.ModuleList, urma: UrmaConfig, **kwargs: Any):
        super().__init__(**kwargs)
        self.aux_decoders = aux_decoders.to(self.device)
        self.urma = urma
        self.mb_aux: list[torch.Tensor] = []
        self.mb_main_low: torch.Tensor | None = None
        self.loss_terms: dict[str, torch.Tensor] = {}  # of the last mini-batch, detached
        self.epoch_losses: list[dict[str, float]] = []
        self._sums: dict[str, torch.Tensor] = {}  # loss terms summed over the epoch, on device
        self._batches = 0

    # training step
    def forward(self) -> torch.Tensor:
        if not self.is_training:
            return self.model(self.mb_x)
        x = self.mb_x
        features = self.model.encode(x)
        p = self.urma.dropout
        self.mb_aux = [
            self.model.decode(F.dropout2d(features, p, training=True), None, head=head)
            for head in self.aux_decoders
        ]
        self.mb_main_low = self.model.decode(features, None)
        return upsample_logits(self.mb_main_low, x.shape[-2:])

    def criterion(self) -> torch.Tensor:
        if not self.is_training:  # evaluation experiences carry ground truth
            return plain_criterion(self)(self.mb_output, self.mb_y)
        u = self.urma
        assert self.mb_main_low is not None  # set by the training forward
        terms = urma_loss_terms(self.mb_output, self.mb_main_low, self.mb_aux, u.confident_top)
        self.loss_terms = {k: v.detach() for k, v in terms.items()}
        loss = terms["ce"] + u.lambda_ent * terms["entropy"] + u.lambda_unc * terms["uncertainty"]
        self.loss_terms["loss"] = loss.detach()
        return loss

    # hooks
    def _before_training_exp(self, **kwargs: Any) -> None:
        self.epoch_losses = []
        self.aux_decoders.to(self.device).train()
        super()._before_training_exp(**kwargs)

    def _before_training_epoch(self, **kwargs: Any) -> None:
        self._sums.clear()
        self._batches = 0
        super()._before_training_epoch(**kwargs)

    def _after_training_iteration(self, **kwargs: Any) -> None:
        for k, v in self.loss_terms.items():
            self._sums[k] = self._sums[k] + v if k in self._sums else v
        self._batches += 1
        super()._after_training_iteration(**kwargs)

    def _after_training_epoch(self, **kwargs: Any) -> None:
        n = max(1, self._batches)  # one host sync per epoch, not per step
        self.epoch_losses.append({k: float(v) / n for k, v in self._sums.items()})
        super()._after_training_epoch(**kwargs)


def make_urma(model: nn.Module, ctx: StrategyContext) -> Urma:
    """URMA with ``adapt.urma`` settings, the shared augmentation and the run's plugins."""
    u, a = ctx.adapt.urma, ctx.adapt
    heads = nn.ModuleList(copy.deepcopy(model.get_submodule("classifier"))
                          for _ in range(u.aux_decoders))
    optimizer = sgd(
        [{"params": model.parameters(), "lr_scale": 1.0},
         {"params": heads.parameters(), "lr_scale": u.aux_lr_mult}],
        a,
    )
    for g in optimizer.param_groups:
        g["lr"] = u.lr * g["lr_scale"]
    plugins = [p for p in recipe_plugins(ctx) if not isinstance(p, OneCycleSchedule)]
    return Urma(
        model=model,
        aux_decoders=heads,
        urma=u,
        optimizer=optimizer,
        criterion=criterion(),
        train_mb_size=a.batch_size,
        train_epochs=u.epochs,
        eval_mb_size=2 * a.batch_size,
        device=ctx.device,
        plugins=[PolySchedule(u.lr, u.poly_power), *plugins],
        evaluator=ctx.evaluator if ctx.evaluator is not None else default_evaluator(),
    )
