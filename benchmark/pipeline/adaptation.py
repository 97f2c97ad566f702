"""Adapt a network to one experience with a strategy; keep the checkpoint of each selection."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

from scenecl.benchmark.data.frames import SceneFrames
from scenecl.strategies.base import CostMeter, StrategyContext
from scenecl.strategies.selection import BestEpochSelection, cpu_state
from scenecl.strategies.spec import LAST, ORACLE_BEST_EPOCH, StrategySpec

if TYPE_CHECKING:
    from avalanche.benchmarks.scenarios.dataset_scenario import DatasetExperience
    from avalanche.training.templates import SupervisedTemplate
    from torch import nn


@dataclass
class Adapted:
    """What training produced: weights per checkpoint selection (CPU copies) and its cost."""

    states: dict[str, dict]
    cost: dict
    epoch_scores: list[dict] = field(default_factory=list)  # oracle selection: per epoch


def adapt(model: nn.Module, experience: DatasetExperience, spec: StrategySpec,
          ctx: StrategyContext, oracle_frames: SceneFrames | None = None,
          instrument: Callable[[SupervisedTemplate], object] | None = None) -> Adapted:
    """Train ``model`` in place on ``experience`` with the strategy of ``spec``, on full batches.

    Every selection of the spec gets its weights: ``last``, and ``oracle-best-epoch`` (scored
    after every epoch on ``oracle_frames.test``, the scene's test frames). The model is left
    with the weights of the spec's first selection. ``instrument``: called with the built
    template before training (``scenecl bench train`` adds its timing plugins)."""
    meter = CostMeter()
    plugins = [meter]
    selection = None
    if ORACLE_BEST_EPOCH in spec.selections:
        if oracle_frames is None:
            raise ValueError(f"strategy {spec.name}: oracle-best-epoch needs the test frames")
        selection = BestEpochSelection(oracle_frames.test.images, oracle_frames.test.labels)
        plugins.append(selection)
    ctx.plugins = [*ctx.plugins, *plugins]
    strategy = spec.build(model, ctx)
    if instrument is not None:
        instrument(strategy)
    strategy.train(experience, drop_last=True)
    states = {LAST: cpu_state(model)}
    if selection is not None:
        assert selection.best_state is not None  # every training epoch is scored
        states[ORACLE_BEST_EPOCH] = selection.best_state
    model.load_state_dict(states[spec.selections[0]])
    cost = {"grad_steps": meter.steps, "samples_seen": meter.samples,
            "peak_rss_mb": round(meter.peak_rss / 2**20, 1)}  # fmt: skip
    return Adapted(states, cost, selection.epoch_scores if selection else [])
