"""Tiny random segmentation experiences and strategy contexts for the strategy tests."""

from __future__ import annotations

import numpy as np
import torch

from scenecl.benchmark.config import Config
from scenecl.benchmark.models.registry import build_model
from scenecl.strategies.base import StrategyContext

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
    from scenecl.benchmark.pipeline.experience import segmentation_dataset

    return segmentation_dataset(*frames(n, seed))


def experience(n: int = 8, seed: int = 0):
    """A one-experience stream's experience, as the benchmark's jobs train on."""
    from scenecl.benchmark.pipeline.experience import scene_experience

    return scene_experience(*frames(n, seed), scene=f"tiny{seed}")


def scene_frames(n: int = 8, seed: int = 0):
    """A scene's frames with ground truth, as the oracle checkpoint selection scores them (the
    same random frames as adaptation and test frames; no poses are needed)."""
    from scenecl.benchmark.data.cache import FrameArrays
    from scenecl.benchmark.data.frames import SceneFrames

    images, labels = frames(n, seed)
    arrays = FrameArrays(images, labels, np.tile(np.eye(4), (n, 1, 1)), [])
    return SceneFrames(f"tiny{seed}", adapt=arrays, test=arrays)


def model(seed: int = 0) -> torch.nn.Module:
    torch.manual_seed(seed)
    return build_model(tiny_config().model)


def context(cfg: Config, **kw) -> StrategyContext:
    return StrategyContext(cfg=cfg, device=torch.device("cpu"), seed=0, **kw)
