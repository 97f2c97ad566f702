"""TENT (Wang, Shelhamer, Liu, Olshausen, Darrell: *Tent: Fully Test-Time Adaptation by Entropy
Minimization*, ICLR 2021), written from the paper's description.

On each arriving chunk the network normalises with the chunk's own batch statistics (not the
running statistics of the source data), predicts, and takes ``adapt.tent.steps`` gradient steps
that minimise the mean entropy of its predictions. Only the batch norms' affine parameters (the
channel-wise scale and shift) are updated; every other weight stays the source network's. The
defaults are the paper's ImageNet setting: SGD, momentum 0.9, learning rate 2.5e-4, one step
per test batch; the updates accumulate over the stream (no episodic reset).

The running statistics still follow the target batches during the updates (momentum 0.1): the
final network that the online protocol evaluates afterwards, in eval mode, normalises with them.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import torch
from torch import nn

from scenecl.strategies.base import StrategyContext
from scenecl.strategies.test_time import TestTimeTemplate, batch_norms, entropy, padded_logits


def configure(model: nn.Module) -> list[nn.Parameter]:
    """Freeze every weight but the batch norms' affine parameters, which it returns."""
    model.requires_grad_(False)
    params = []
    for bn in batch_norms(model):
        for p in (bn.weight, bn.bias):
            if p is not None:
                p.requires_grad_(True)
                params.append(p)
    return params


@contextlib.contextmanager
def chunk_statistics(model: nn.Module) -> Iterator[None]:
    """Batch norms normalise with the batch's statistics and leave the running ones as they
    are (momentum 0), then return to eval mode."""
    bns = batch_norms(model)
    momenta = [bn.momentum for bn in bns]
    try:
        for bn in bns:
            bn.train()
            bn.momentum = 0.0
        yield
    finally:
        for bn, m in zip(bns, momenta, strict=True):
            bn.momentum = m
            bn.eval()


class Tent(TestTimeTemplate):
    """Entropy minimisation of the batch norms' affine parameters, on each chunk."""

    def criterion(self) -> torch.Tensor:
        return entropy(self.mb_output)

    def forward(self) -> torch.Tensor:
        return padded_logits(self.model, self.mb_x)

    def logits(self, x: torch.Tensor) -> torch.Tensor:
        self.model.eval()
        with chunk_statistics(self.model):
            return padded_logits(self.model, x)


def make_tent(model: nn.Module, ctx: StrategyContext) -> Tent:
    t = ctx.adapt.tent
    optimizer = torch.optim.SGD(configure(model), lr=t.lr, momentum=t.momentum)
    return Tent(model=model, optimizer=optimizer, ctx=ctx, steps=t.steps)
