"""Tiny random segmentation experiences and strategy contexts for the strategy tests."""

from __future__ import annotations

import numpy as np
import torch

from benchmark.config import Config
from benchmark.models import build_model
from strategies.base import StrategyContext

SIZE = (64, 96)


def tiny_config(**adapt) -> Config:
    """1 epoch, batch 4, 64×96 images; ``adapt`` overrides fields of the adapt section."""
    cfg = Config()
    cfg.data.image_size = SIZE
    cfg.adapt.epochs = 1
    cfg.adapt.batch_size = 4
    cfg.adapt.urma.epochs = 1
    for k, v in adapt.items():
        setattr(cfg.adapt, k, v)
    return cfg


def frames(n: int = 8, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Random uint8 images and NYU40 labels (0 = unlabeled), smooth enough to be learnable."""
    rng = np.random.default_rng(seed)
    h, w = SIZE
    labels = np.repeat(np.repeat(rng.integers(0, 41, (n, h // 16, w // 16)), 16, 1), 16, 2)
    images = (labels[..., None] * np.array([5, 3, 7]) % 256).astype(np.uint8)
    images = np.clip(images + rng.integers(0, 40, images.shape), 0, 255).astype(np.uint8)
    return images, labels.astype(np.uint8)


def dataset(n: int = 8, seed: int = 0):
    from benchmark.scenario import segmentation_dataset

    return segmentation_dataset(*frames(n, seed))


def experience(n: int = 8, seed: int = 0):
    from avalanche.benchmarks.scenarios.dataset_scenario import DatasetExperience

    return DatasetExperience(dataset=dataset(n, seed), current_experience=0)


def model(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_model(tiny_config().model)


def context(cfg: Config, **kw) -> StrategyContext:
    return StrategyContext(cfg=cfg, device=torch.device("cpu"), seed=0, **kw)
