"""Experience replay, the paper's method (2-Pred): every mini-batch mixes pseudo-labelled frames
of the current scene with replayed samples from a fixed memory, at an exact ratio.

The memory holds N_M pre-training samples with ground truth, drawn once with a local seeded RNG
(and, in the sequential protocol, ``replay.scene_memory_size`` pseudo-labelled samples of past
scenes, assembled by the runner; the total is explicit in the cost accounting). With
``adapt.batch_size`` new samples and ratio new:memory = a:b, each batch holds exactly
``batch_size`` new and ``batch_size * b / a`` replayed samples (8 + 2 for 4:1), so replay and
fine-tuning see the same new samples per step. Batches are exact because the recipe trains on
full batches (``drop_last=True``: Avalanche's ``ReplayDataLoader`` mixes exactly only then).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from avalanche.training.plugins import ReplayPlugin
from avalanche.training.storage_policy import ExemplarsBuffer
from torch import nn

from scenecl.benchmark.config import ReplayConfig
from scenecl.strategies.base import RecipeTemplate, StrategyContext
from scenecl.strategies.finetune import make_finetune

if TYPE_CHECKING:
    from avalanche.benchmarks.scenarios.dataset_scenario import DatasetExperience
    from avalanche.benchmarks.utils import AvalancheDataset
    from avalanche.training.templates import SupervisedTemplate


def memory_size(cfg: ReplayConfig, pool: int) -> int:
    """N_M: explicit ``memory_size``, else ``memory_fraction`` of the pre-training pool."""
    n = cfg.memory_size if cfg.memory_size is not None else round(cfg.memory_fraction * pool)
    return max(1, min(n, pool))


def draw_memory(pool: int, cfg: ReplayConfig, seed: int) -> np.ndarray:
    """Indices of the replay memory in the pre-training pool (local RNG, sorted)."""
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(pool, memory_size(cfg, pool), replace=False))


class FixedMemory(ExemplarsBuffer):
    """A replay memory filled once and never updated by training."""

    def __init__(self, memory: AvalancheDataset):
        super().__init__(max_size=len(memory))
        self.buffer = memory

    def post_adapt(self, agent_state: Any, exp: DatasetExperience) -> None:
        pass  # fixed: the runner decides what the memory holds

    def update(self, strategy: SupervisedTemplate, **kwargs: Any) -> None:
        pass  # what ReplayPlugin calls after each experience (the base one warns, deprecated)

    def resize(self, strategy: SupervisedTemplate, new_size: int) -> None:
        raise NotImplementedError("the replay memory has a fixed size")


def make_replay(model: nn.Module, ctx: StrategyContext) -> RecipeTemplate:
    if ctx.memory is None:
        raise ValueError("replay needs ctx.memory (pre-training samples with ground truth)")
    a = ctx.adapt
    storage = FixedMemory(ctx.memory)
    plugin = ReplayPlugin(
        mem_size=storage.max_size,
        batch_size=a.batch_size,
        batch_size_mem=a.replay.memory_batch_size(a.batch_size),
        storage_policy=storage,
    )
    return make_finetune(model, ctx, plugins=[plugin])
