"""CoTTA (Wang, Fink, Van Gool, Dai: *Continual Test-Time Domain Adaptation*, CVPR 2022),
written from the paper's description.

- A teacher, the exponential moving average of the student (``adapt.cotta.ema``, 0.999),
  labels each arriving chunk. Where its mean confidence on a frame is below
  ``adapt.cotta.threshold``, the frame's label is its prediction averaged over
  ``adapt.cotta.augmentations`` augmented views (colour jitter, flip, rescaling; each view's
  prediction is mapped back before averaging).
- The student, every weight of the network, takes ``adapt.cotta.steps`` Adam steps on the
  cross-entropy between its prediction and the teacher's soft label.
- Stochastic restore: after each step, every weight returns to its source value (the
  pre-trained network's) with probability ``adapt.cotta.restore``, which keeps the network from
  drifting far over a long stream.

The teacher's prediction is the method's output: it is what the online protocol scores. The
defaults are the paper's CIFAR10-to-CIFAR10-C setting. The network that is saved and evaluated
after the stream is the teacher.
"""

from __future__ import annotations

import copy
from typing import Any

import torch
import torch.nn.functional as F
from avalanche.core import SupervisedPlugin
from torch import nn

from scenecl.benchmark.data.augment import color_jitter
from scenecl.strategies.base import StrategyContext
from scenecl.strategies.test_time import TestTimeTemplate, padded_logits

SCALES = (0.75, 1.25)  # the range of the views' rescaling
JITTER = 0.2  # the views' colour jitter


def augmented_probabilities(model: nn.Module, x: torch.Tensor, views: int,
                            generator: torch.Generator) -> torch.Tensor:
    """The mean softmax of ``model`` over ``views`` augmented views of images ``x``, each mapped
    back to ``x``'s pixels: colour jitter, a horizontal flip (p = 0.5) and a rescaling."""
    h, w = x.shape[-2:]
    total = torch.zeros(0)
    for _ in range(views):
        v = color_jitter(x.clone(), JITTER, generator)
        flip = bool(torch.rand(1, generator=generator) < 0.5)
        s = float(SCALES[0] + (SCALES[1] - SCALES[0]) * torch.rand(1, generator=generator))
        if flip:
            v = v.flip(-1)
        v = F.interpolate(v, size=(max(32, round(h * s)), max(32, round(w * s))),
                          mode="bilinear", align_corners=False)
        p = F.interpolate(padded_logits(model, v), size=(h, w), mode="bilinear",
                          align_corners=False).softmax(1)
        p = p.flip(-1) if flip else p
        total = p if total.numel() == 0 else total + p
    return total / views


class Teacher(SupervisedPlugin):
    """The mean teacher and the stochastic restore, after every update of the student."""

    def __init__(self, student: nn.Module, source: dict[str, torch.Tensor], ema: float,
                 restore: float, seed: int):
        super().__init__()
        self.model = copy.deepcopy(student).eval().requires_grad_(False)
        self.source = {k: v.detach().clone() for k, v in source.items()}
        self.ema, self.restore = ema, restore
        self.generator = torch.Generator().manual_seed(seed)
        self.updates = 0  # the teacher's version: what its labels were computed with

    def after_update(self, strategy: Any, **kwargs: Any) -> None:
        student = dict(strategy.model.named_parameters())
        buffers = dict(strategy.model.named_buffers())
        with torch.no_grad():
            for name, p in self.model.named_parameters():
                p.mul_(self.ema).add_(student[name].detach(), alpha=1 - self.ema)
            for name, b in self.model.named_buffers():  # batch-norm statistics follow too
                b.copy_(buffers[name])
            for name, p in student.items():  # the restore draws on the CPU: device-independent
                keep = torch.rand(p.shape, generator=self.generator) >= self.restore
                p.copy_(torch.where(keep.to(p.device), p, self.source[name].to(p.device)))
        self.updates += 1


class Cotta(TestTimeTemplate):
    """A student trained on a mean teacher's augmentation-averaged soft labels."""

    def __init__(self, *, model: nn.Module, ctx: StrategyContext):
        c = ctx.adapt.cotta
        source = ctx.source_state if ctx.source_state is not None else model.state_dict()
        self.teacher = Teacher(model, source, c.ema, c.restore, ctx.seed)
        self.settings = c
        self.views = torch.Generator().manual_seed(ctx.seed + 1)
        self._labels: tuple[int, torch.Tensor, torch.Tensor] | None = None  # the last ones
        super().__init__(model=model, optimizer=torch.optim.Adam(model.parameters(), lr=c.lr),
                         ctx=ctx, steps=c.steps, plugins=[self.teacher])

    def teacher_probabilities(self, x: torch.Tensor) -> torch.Tensor:
        """The teacher's soft labels of ``x``: its softmax, or, on frames where its mean
        confidence is below the threshold, the mean over augmented views. The chunk's labels
        are computed once: for its prediction, then reused by its first update."""
        last = self._labels
        if (last is not None and last[0] == self.teacher.updates and last[1].shape == x.shape
                and torch.equal(last[1], x)):
            return last[2]
        with torch.no_grad():
            p = padded_logits(self.teacher.model, x).softmax(1)
            unsure = p.max(1).values.mean((1, 2)) < self.settings.threshold
            if unsure.any():
                p[unsure] = augmented_probabilities(self.teacher.model, x[unsure],
                                                    self.settings.augmentations, self.views)
        self._labels = (self.teacher.updates, x, p)
        return p

    def forward(self) -> torch.Tensor:
        return padded_logits(self.model, self.mb_x)

    def criterion(self) -> torch.Tensor:
        target = self.teacher_probabilities(self.mb_x)
        return -(target * self.mb_output.log_softmax(1)).sum(1).mean()

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        return self.teacher_probabilities(x).log()

    def final_model(self) -> nn.Module:
        """The network the stream ends with: the teacher (CoTTA's output)."""
        return self.teacher.model


def make_cotta(model: nn.Module, ctx: StrategyContext) -> Cotta:
    return Cotta(model=model, ctx=ctx)
