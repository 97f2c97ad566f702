"""What the test-time-adaptation baselines (TENT, CoTTA) share: an Avalanche template that
adapts on the unlabelled frames of the online stream as they arrive, and predicts them itself.

The online protocol (:mod:`scenecl.benchmark.pipeline.online`) asks a template that has
:meth:`TestTimeTemplate.predict_frames` for the predictions that are scored, because these
methods predict in their own way (TENT with the chunk's batch statistics, CoTTA with its
teacher); any other strategy's network predicts as in evaluation. The frames' targets are
never read: the online stream hands these templates its chunks with every label unlabelled.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from avalanche.training.templates import SupervisedTemplate
from torch import nn

from scenecl.benchmark.data.datasets import as_tensor, predicted_nyu40, to_image_tensor
from scenecl.benchmark.metrics.plugin import default_evaluator
from scenecl.strategies.base import StrategyContext


def padded_logits(model: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``model(x)`` for images of any size: edge-padded to multiples of 32 (Fast-SCNN's
    stride), the logits cropped back."""
    h, w = x.shape[-2:]
    pad_h, pad_w = -h % 32, -w % 32
    if pad_h or pad_w:
        x = F.pad(x, (0, pad_w, 0, pad_h), mode="replicate")
    return model(x)[..., :h, :w]


def entropy(logits: torch.Tensor) -> torch.Tensor:
    """Mean over pixels of the softmax entropy −Σ_c p_c log p_c of logits (B, C, H, W)."""
    logp = logits.log_softmax(1)
    return -(logp.exp() * logp).sum(1).mean()


def batch_norms(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


class TestTimeTemplate(SupervisedTemplate):
    """A template of the online protocol's test-time adaptation: it trains on each chunk (one
    mini-batch of the chunk's frames, ``steps`` times) and predicts the frames itself."""

    __test__ = False  # not a pytest class, despite its name

    def __init__(self, *, model: nn.Module, optimizer: torch.optim.Optimizer,
                 ctx: StrategyContext, steps: int, plugins: list | None = None):
        super().__init__(
            model=model, optimizer=optimizer, criterion=nn.Identity(),
            train_mb_size=ctx.cfg.online.chunk, train_epochs=steps,
            eval_mb_size=ctx.cfg.online.chunk, device=ctx.device,
            evaluator=ctx.evaluator if ctx.evaluator is not None else default_evaluator(),
            plugins=[*(plugins or []), *ctx.plugins],
        )  # fmt: skip

    def train(self, experiences: Any, eval_streams: Any = None, **kwargs: Any) -> Any:
        kwargs.setdefault("drop_last", False)  # the last chunk may be short: adapt on it too
        return super().train(experiences, eval_streams, **kwargs)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        """What the method predicts for images ``x`` (B, 3, H, W) in [0, 1], without gradients."""
        raise NotImplementedError

    def predict_frames(self, images: np.ndarray) -> np.ndarray:
        """NYU40 ids (N, H, W) uint8 of uint8 frames (N, H, W, 3), predicted as one batch: the
        chunk, as these methods see it."""
        x = to_image_tensor(as_tensor(np.ascontiguousarray(images)).to(self.device))
        with torch.no_grad():
            return predicted_nyu40(self.logits(x)).cpu().numpy()
