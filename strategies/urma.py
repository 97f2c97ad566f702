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

The paper benchmarked here reports URMA's best of 10 epochs per scene (an oracle advantage): after
every epoch the model is scored on the evaluation experiences (ground truth, plain forward), the
scores are kept in :attr:`Urma.epoch_metrics` and the weights of the best epoch (by accuracy on
the first evaluation experience) can be loaded with :meth:`Urma.load_weights`. The auxiliary
decoders live in the strategy, never in the model: what is saved and evaluated is a plain network.
"""

from __future__ import annotations

import copy
from collections.abc import Iterable

import torch
import torch.nn.functional as F
from avalanche.core import SupervisedPlugin
from avalanche.training.templates import SupervisedTemplate
from torch import nn

from benchmark.config import UrmaConfig
from benchmark.datasets import IGNORE_INDEX, SegmentationDataset
from benchmark.evaluate import score_model
from benchmark.models.resize import upsample_logits
from strategies.base import OneCycleSchedule, StrategyContext, criterion, recipe_plugins, sgd


# -- the loss -------------------------------------------------------------------------------
def confident_pseudo_labels(prob: torch.Tensor, top: float) -> torch.Tensor:
    """Class-balanced confident self pseudo-labels from a softmax ``prob`` (B, C, H, W).

    Each pixel gets its argmax class; per class, only the ``round(top × n_c)`` (at least one)
    most confident of that class's n_c pixels in the batch are kept, the others become
    ``IGNORE_INDEX``. One sort by (class, confidence) ranks every pixel within its class: no
    loop over pixels or classes."""
    conf, label = prob.max(1)
    cls, score = label.reshape(-1), conf.reshape(-1)
    # one sort by class, then confidence: 2·class + confidence (≤ 1) in float64 is exact
    order = torch.argsort(cls.double() * 2 + score.double(), stable=True)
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

    def before_training_exp(self, strategy, **kwargs):
        total = max(1, strategy.train_epochs * len(strategy.dataloader))
        for g in strategy.optimizer.param_groups:
            g.setdefault("lr_scale", 1.0)
            g["initial_lr"] = self.lr * g["lr_scale"]
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            strategy.optimizer, lambda step: (1.0 - min(step, total) / total) ** self.power
        )

    def after_update(self, strategy, **kwargs):
        self.scheduler.step()

    def after_training_exp(self, strategy, **kwargs):
        self.scheduler = None


# -- per-epoch oracle -------------------------------------------------------------------------
def _experiences(streams) -> list:
    """Flatten a list of experiences and/or streams (iterables of experiences)."""
    out = []
    for s in streams:
        out.extend(s if isinstance(s, Iterable) else [s])
    return out


def _experience_name(exp, index: int) -> str:
    """``stream/scene`` (or ``stream/k``); an experience outside a stream is ``eval<index>``."""
    try:
        stream = exp.origin_stream.name
    except AssertionError:  # Avalanche asserts instead of returning None when unset
        stream = f"eval{index}"
    tag = getattr(exp, "scene", None)
    if tag is None:
        try:
            tag = exp.current_experience
        except AssertionError:
            tag = index
    return f"{stream}/{tag}"


def _frames(exp):
    """The uint8 frames (``images``, NYU40 ``labels``) behind an evaluation experience."""
    inner = getattr(exp.dataset, "_datasets", [])
    if len(inner) == 1 and isinstance(inner[0], SegmentationDataset) \
            and len(inner[0]) == len(exp.dataset):
        return inner[0]
    raise ValueError("URMA's per-epoch evaluation needs experiences over one "
                     "SegmentationDataset (benchmark.scenario.segmentation_dataset)")


def _cpu_state(model: nn.Module) -> dict:
    return {k: v.detach().to("cpu", copy=True) for k, v in model.state_dict().items()}


class BestEpochTracker:
    """Scores the model after every epoch (with :func:`score_model`, as the runner scores it:
    an inference copy, training is untouched) and keeps the best (by accuracy on the first
    evaluation experience) and the last weights of the current experience."""

    def __init__(self, eval_streams, batch_size: int):
        self.experiences = _experiences(eval_streams)
        self.names = [_experience_name(e, i) for i, e in enumerate(self.experiences)]
        self.frames = [_frames(e) for e in self.experiences]
        self.batch_size = batch_size
        self.reset()

    def reset(self) -> None:
        self.epoch_metrics: list[dict] = []
        self.best_epoch: int | None = None
        self.best_state: dict | None = None
        self.last_state: dict | None = None

    def observe(self, model: nn.Module, device, entry: dict) -> dict:
        """Add the scores of ``model`` to ``entry`` (which has ``epoch``) and record it."""
        streams = {
            name: score_model(model, f.images, f.labels, self.batch_size, device).compute()
            for name, f in zip(self.names, self.frames, strict=True)
        }
        entry["streams"] = {n: {"accuracy": s["accuracy"], "miou": s["miou"]}
                            for n, s in streams.items()}
        self.last_state = _cpu_state(model)
        if streams:
            first = streams[self.names[0]]
            entry.update(accuracy=first["accuracy"], miou=first["miou"])
        best = None if self.best_epoch is None else self.epoch_metrics[self.best_epoch - 1]
        # without evaluation experiences there is no oracle: "best" is the last epoch
        if best is None or not streams or entry["accuracy"] > best["accuracy"]:
            self.best_epoch, self.best_state = entry["epoch"], self.last_state
        self.epoch_metrics.append(entry)
        return entry


# -- the strategy -----------------------------------------------------------------------------
class Urma(SupervisedTemplate):
    """URMA on Avalanche's SupervisedTemplate: its own forward (clean main + corrupted auxiliary
    decoders) and criterion (the URMA loss) while training; plain forward and cross-entropy
    against the ground truth in evaluation."""

    def __init__(self, *, aux_decoders: nn.ModuleList, urma: UrmaConfig,
                 eval_streams=(), **kwargs):
        super().__init__(**kwargs)
        self.aux_decoders = aux_decoders.to(self.device)
        self.urma = urma
        self.tracker = BestEpochTracker(eval_streams, self.eval_mb_size)
        self.mb_aux: list[torch.Tensor] = []
        self.mb_main_low: torch.Tensor | None = None
        self.loss_terms: dict[str, torch.Tensor] = {}  # of the last mini-batch, detached
        self._sums: dict[str, torch.Tensor] = {}  # loss terms summed over the epoch, on device
        self._batches = 0

    # results
    @property
    def epoch_metrics(self) -> list[dict]:
        """Per epoch of the last experience: ``epoch``, mean loss terms, ``accuracy``/``miou`` on
        the first evaluation experience and ``streams`` (every evaluation experience)."""
        return self.tracker.epoch_metrics

    @property
    def best_epoch(self) -> int | None:
        return self.tracker.best_epoch

    def load_weights(self, which: str = "best") -> int:
        """Put the ``"best"`` (oracle) or ``"last"`` epoch's weights into the model; returns
        that epoch's number."""
        t = self.tracker
        if which not in ("best", "last"):
            raise ValueError(f"which must be 'best' or 'last', got {which!r}")
        if t.last_state is None:
            raise RuntimeError("URMA has not trained yet: no epoch weights to load")
        state, epoch = ((t.best_state, t.best_epoch) if which == "best"
                        else (t.last_state, t.epoch_metrics[-1]["epoch"]))
        self.model.load_state_dict(state)
        return epoch

    def load_best(self) -> int:
        return self.load_weights("best")

    def load_last(self) -> int:
        return self.load_weights("last")

    # training step
    def forward(self):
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

    def criterion(self):
        if not self.is_training:  # evaluation experiences carry ground truth
            return self._criterion(self.mb_output, self.mb_y)
        u = self.urma
        terms = urma_loss_terms(self.mb_output, self.mb_main_low, self.mb_aux, u.confident_top)
        self.loss_terms = {k: v.detach() for k, v in terms.items()}
        loss = terms["ce"] + u.lambda_ent * terms["entropy"] + u.lambda_unc * terms["uncertainty"]
        self.loss_terms["loss"] = loss.detach()
        return loss

    # hooks
    def _before_training_exp(self, **kwargs):
        self.tracker.reset()
        self.aux_decoders.to(self.device).train()
        super()._before_training_exp(**kwargs)

    def _before_training_epoch(self, **kwargs):
        self._sums.clear()
        self._batches = 0
        super()._before_training_epoch(**kwargs)

    def _after_training_iteration(self, **kwargs):
        for k, v in self.loss_terms.items():
            self._sums[k] = self._sums[k] + v if k in self._sums else v
        self._batches += 1
        super()._after_training_iteration(**kwargs)

    def _after_training_epoch(self, **kwargs):
        n = max(1, self._batches)
        entry = {"epoch": len(self.tracker.epoch_metrics) + 1,
                 **{k: float(v) / n for k, v in self._sums.items()}}
        self.tracker.observe(self.model, self.device, entry)
        super()._after_training_epoch(**kwargs)


def make_urma(model, ctx: StrategyContext) -> Urma:
    """URMA with ``adapt.urma`` settings, the shared augmentation and the run's plugins."""
    u, a = ctx.adapt.urma, ctx.adapt
    heads = nn.ModuleList(copy.deepcopy(model.classifier) for _ in range(u.aux_decoders))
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
        eval_streams=ctx.eval_streams,
        optimizer=optimizer,
        criterion=criterion(),
        train_mb_size=a.batch_size,
        train_epochs=u.epochs,
        eval_mb_size=2 * a.batch_size,
        device=ctx.device,
        plugins=[PolySchedule(u.lr, u.poly_power), *plugins],
        evaluator=ctx.evaluator,
    )
