"""An inference-only copy of a network: eval mode, batch norms folded into the convolutions.

Folding removes a memory-bound pass per layer (~10% of Fast-SCNN's CPU inference time); the
copy leaves the caller's (training) network untouched.
"""

from __future__ import annotations

import copy

from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval


def fold_batchnorm(module: nn.Module) -> nn.Module:
    """In place: every ``Conv2d`` directly followed by a ``BatchNorm2d`` inside an
    ``nn.Sequential`` becomes one convolution (the batch norm is replaced by ``Identity``)."""
    for child in module.children():
        fold_batchnorm(child)
    if isinstance(module, nn.Sequential):
        for i in range(len(module) - 1):
            conv, bn = module[i], module[i + 1]
            if isinstance(conv, nn.Conv2d) and isinstance(bn, nn.BatchNorm2d):
                module[i] = fuse_conv_bn_eval(conv, bn)
                module[i + 1] = nn.Identity()
    return module


def inference_copy(model: nn.Module) -> nn.Module:
    """A deep copy in eval mode with folded batch norms, for prediction only."""
    net = copy.deepcopy(model).eval()
    fold_batchnorm(net)
    for p in net.parameters():
        p.requires_grad_(False)
    net.is_inference_copy = True  # type: ignore[assignment]  # a plain marker, not a tensor
    return net


def as_inference(model: nn.Module) -> nn.Module:
    """``model`` itself if it is already an inference copy, else a new one."""
    return model if getattr(model, "is_inference_copy", False) else inference_copy(model)
