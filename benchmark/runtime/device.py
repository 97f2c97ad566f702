"""Device choice, CPU thread settings and seeding — one place for each."""

from __future__ import annotations

import logging
import os
import random

import numpy as np
import torch

from scenecl.benchmark.errors import ConfigError

log = logging.getLogger(__name__)


def resolve_device(name: str = "auto") -> torch.device:
    """``"auto"`` → CUDA when available, else CPU; ``"cpu"``, ``"cuda"``, ``"cuda:1"`` as given."""
    if name == "auto":
        return _tuned(torch.device("cuda" if torch.cuda.is_available() else "cpu"))
    try:
        device = torch.device(name)
    except RuntimeError:
        raise ConfigError(f"device {name!r} is not a device; use auto, cpu or cuda") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} requested but CUDA is not available; use device=auto")
    return _tuned(device)


def _tuned(device: torch.device) -> torch.device:
    """On CUDA, let cuDNN pick the fastest convolution algorithms for the (fixed) image size;
    they are timed once per input shape."""
    if device.type == "cuda":
        torch.backends.cudnn.benchmark = True
    return device


def configure_threads(num_threads: int | None = None) -> int:
    """Use every core for intra-op parallelism (torch's default may be lower, e.g. under
    cgroups); ``SCENECL_THREADS`` overrides. Returns the number in effect."""
    n = num_threads or int(os.environ.get("SCENECL_THREADS", 0)) or len(os.sched_getaffinity(0))
    if torch.get_num_threads() != n:
        torch.set_num_threads(n)
    return n


def seed_everything(seed: int) -> torch.Generator:
    """Seed Python, numpy and torch (all devices); returns a CPU generator seeded alike, for
    the data order and augmentation draws that must be reproducible independently of the
    device."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)
