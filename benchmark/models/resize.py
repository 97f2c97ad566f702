"""Bilinear resizing whose backward is two small matrix products.

``F.interpolate(..., mode="bilinear", align_corners=False)`` is linear and separable:
``out = A_h @ x @ A_wᵀ`` with interpolation matrices of two taps per row. PyTorch's CPU kernel for
the *backward* of bilinear upsampling took 17% of a Fast-SCNN training step; as matmuls on BLAS
a step is 5–13% faster (``scenecl bench train`` compares both; its loop also updates metrics).
Without autograd the forward kernel is already fast and is used as is.
"""

from __future__ import annotations

from functools import lru_cache

import torch
import torch.nn.functional as F


@lru_cache(maxsize=64)
def _matrix(n_in: int, n_out: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """(n_out, n_in) weights of ``align_corners=False`` bilinear sampling, as PyTorch defines it:
    source coordinate (i + 0.5)·n_in/n_out − 0.5, clamped at 0, two neighbours."""
    with torch.inference_mode(False):  # cached: must also serve autograd after an inference call
        src = (torch.arange(n_out, dtype=torch.float64) + 0.5) * (n_in / n_out) - 0.5
        src = src.clamp(min=0)
        lo = src.floor().long().clamp(max=n_in - 1)
        hi = (lo + 1).clamp(max=n_in - 1)
        frac = src - lo
        a = torch.zeros(n_out, n_in, dtype=torch.float64)
        rows = torch.arange(n_out)
        a.index_put_((rows, lo), 1 - frac, accumulate=True)
        a.index_put_((rows, hi), frac, accumulate=True)
        return a.to(device=device, dtype=dtype)


def resize_bilinear(x: torch.Tensor, size) -> torch.Tensor:
    """``x`` (B, C, h, w) resized to ``size`` (H, W); equals ``F.interpolate(x, size,
    mode="bilinear", align_corners=False)`` up to float rounding, in ``x``'s memory format."""
    h, w = x.shape[-2:]
    out_h, out_w = (int(s) for s in size)
    if (h, w) == (out_h, out_w):
        return x
    if not (torch.is_grad_enabled() and x.requires_grad):
        return F.interpolate(x, size=(out_h, out_w), mode="bilinear", align_corners=False)
    a_h = _matrix(h, out_h, x.device, x.dtype)
    a_w = _matrix(w, out_w, x.device, x.dtype)
    if not x.is_contiguous(memory_format=torch.channels_last):
        return torch.matmul(torch.matmul(a_h, x.contiguous()), a_w.T)
    b, c = x.shape[:2]
    nhwc = x.permute(0, 2, 3, 1)  # a contiguous view
    rows = torch.matmul(a_h, nhwc.reshape(b, h, w * c))  # (b, H, w·c)
    out = torch.matmul(a_w, rows.reshape(b * out_h, w, c))  # (b·H, W, c)
    return out.reshape(b, out_h, out_w, c).permute(0, 3, 1, 2)


def upsample_logits(logits: torch.Tensor, size) -> torch.Tensor:
    """Class logits resized to the image ``size``: NCHW when they will be differentiated
    (cross-entropy is faster on it), else in their own format (channels last, which the maximum
    over classes reads fastest)."""
    if torch.is_grad_enabled() and logits.requires_grad:
        logits = logits.contiguous()
    return resize_bilinear(logits, size)
