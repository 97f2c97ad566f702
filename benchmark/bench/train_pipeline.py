"""The two loops that bound ``scenecl bench train``'s training figures.

- ``bare_step``: forward, loss, backward and optimizer step on one fixed batch already in memory:
  the network's own limit, with the optimizer and batch composition of the loop it bounds (SGD
  for adaptation, batch + replayed samples for replay; the pre-training optimizer for
  pre-training).
- ``pipeline``: the real code paths on the config's cached frames: pre-training's
  :func:`~scenecl.benchmark.pipeline.pretraining.train_epoch` over the first frames of the pool, and
  adaptation's :func:`~scenecl.benchmark.pipeline.adaptation.adapt` (the Avalanche template with
  the shared recipe, replay memory, oracle selection and evaluator) on a scene's adaptation frames
  with their ground truth as targets (the mapping is timed by ``bench mapping``). Each stage is
  timed with a :class:`~scenecl.benchmark.runtime.stage_clock.StageClock`.
"""

from __future__ import annotations

import math
import time
import warnings

import torch
from avalanche.core import SupervisedPlugin
from torch.utils.data import DataLoader

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.cache import FrameArrays
from scenecl.benchmark.data.datasets import SegmentationDataset
from scenecl.benchmark.data.frames import FrameStore
from scenecl.benchmark.metrics.plugin import default_evaluator
from scenecl.benchmark.models.registry import build_model
from scenecl.benchmark.pipeline.adaptation import adapt
from scenecl.benchmark.pipeline.experience import scene_experience
from scenecl.benchmark.pipeline.job import JobEnv, pretrain_memory
from scenecl.benchmark.pipeline.pretraining import (
    pretrain_loader,
    pretrain_optimizer,
    segmentation_loss,
    train_epoch,
)
from scenecl.benchmark.runtime.device import seed_everything
from scenecl.benchmark.runtime.stage_clock import StageClock
from scenecl.strategies.base import StrategyContext, criterion, sgd
from scenecl.strategies.registry import resolve

ADAPT_STRATEGIES = ("finetune", "replay", "urma")


def _stamp(clock: StageClock, stage: str, end: bool = False):
    """A training callback that laps ``stage`` (``end``: and closes the iteration)."""
    def callback(self, strategy, **kwargs):
        if strategy.is_training:  # not the oracle selection's evaluations
            clock.lap(stage)
            if end:
                clock.end_iteration()
    return callback


def stage_plugins(clock: StageClock) -> tuple[SupervisedPlugin, SupervisedPlugin]:
    """Two plugins that lap ``clock`` at Avalanche's training callbacks: ``first`` goes before
    every other plugin (its callbacks run first), ``last`` after all of them, the evaluator's
    metric updates included. Between them each stage is one span of the template's
    ``training_epoch``."""

    class First(SupervisedPlugin):
        before_training_iteration = _stamp(clock, "data")  # the loader's batch, on the device
        before_forward = _stamp(clock, "other")  # zero_grad, other plugins' iteration start
        before_backward = _stamp(clock, "forward")  # forward and criterion
        after_backward = _stamp(clock, "backward")
        after_update = _stamp(clock, "step")
        after_training_iteration = _stamp(clock, "other")  # after_update plugins (schedule)

    class Last(SupervisedPlugin):
        before_training_epoch = _stamp(clock, "epoch_end")  # the first one only starts
        before_forward = _stamp(clock, "augment")
        before_backward = _stamp(clock, "other")
        before_update = _stamp(clock, "other")
        after_training_iteration = _stamp(clock, "metrics", end=True)  # evaluator updates

        def after_training_exp(self, strategy, **kwargs):
            clock.lap("epoch_end")  # the last epoch's end: the loader's stop, selection
            clock.flush()

    return First(), Last()


def _instrument(clock: StageClock):
    first, last = stage_plugins(clock)

    def insert(strategy) -> None:
        strategy.plugins.insert(0, first)
        strategy.plugins.append(last)
    return insert


def fixed_batch(frames: FrameArrays, n: int, device) -> tuple[torch.Tensor, torch.Tensor]:
    """The first ``n`` frames as a training batch on ``device`` (the loaders' encoding)."""
    images, targets = next(iter(DataLoader(SegmentationDataset.from_frames(frames),
                                           batch_size=n)))
    return images.to(device), targets.to(device)


def time_bare_step(model, optimizer, loss_fn, batch, device, warmup: int,
                   iterations: int) -> float:
    """Images/s of forward, loss, backward and step on one fixed batch."""
    images, targets = batch
    model.train()
    stamps = []
    for _ in range(warmup + iterations):
        loss = loss_fn(model, images, targets)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        stamps.append(time.perf_counter())
    steady = stamps[warmup - 1:]
    return (len(steady) - 1) * len(images) / (steady[-1] - steady[0])


def seeded_model(cfg: Config, device, seed: int = 0):
    """A freshly initialised network, the same for every loop timed."""
    torch.manual_seed(seed)
    return build_model(cfg.model).to(device)


def head(frames: FrameArrays, n: int) -> FrameArrays:
    return FrameArrays(frames.images[:n], frames.labels[:n], frames.poses[:n], frames.refs[:n])


class TrainLoops:
    """The bare and pipeline loops of one config, on its cached frames (loaded once)."""

    def __init__(self, cfg: Config, device, warmup: int, iterations: int):

        self.cfg, self.device = cfg, device
        self.warmup, self.iterations = warmup, iterations
        self.env = JobEnv(device, FrameStore(cfg))
        # enough frames for the timed steps in one epoch, where the pool has them
        self.pool = head(self.env.frames.pretrain("train"),
                         cfg.pretrain.batch_size * (warmup + iterations))
        self.scene = self.env.frames.scene(cfg.data.scenes[0])
        self.memory, _ = pretrain_memory(cfg, self.env)

    def _model(self):
        return seeded_model(self.cfg, self.device)

    # -- the network's limit ----------------------------------------------------------------
    def bare_pretrain(self) -> float:

        m = self.cfg.model
        model = self._model()
        batch = fixed_batch(self.pool, self.cfg.pretrain.batch_size, self.device)
        return time_bare_step(
            model, pretrain_optimizer(model, self.cfg),
            lambda net, x, y: segmentation_loss(net, x, y, m.aux, m.aux_weight),
            batch, self.device, self.warmup, self.iterations)  # fmt: skip

    def bare_adapt(self, replayed: int = 0) -> float:
        """The adaptation recipe's step on ``batch_size`` (+ ``replayed``) images."""

        model = self._model()
        loss = criterion()
        batch = fixed_batch(self.scene.adapt, self.cfg.adapt.batch_size + replayed, self.device)
        return time_bare_step(model, sgd(model.parameters(), self.cfg.adapt),
                              lambda net, x, y: loss(net(x), y), batch, self.device,
                              self.warmup, self.iterations)

    def replayed(self) -> int:
        a = self.cfg.adapt
        return a.replay.memory_batch_size(a.batch_size)

    # -- the real loops ------------------------------------------------------------------------
    def pipeline_pretrain(self) -> dict:

        gen = seed_everything(0)
        model = self._model()
        optimizer = pretrain_optimizer(model, self.cfg)
        loader = pretrain_loader(self.pool, self.cfg, gen, self.device)
        epochs = math.ceil((self.warmup + self.iterations) / len(loader))
        clock = StageClock(self.device)
        for epoch in range(epochs):  # the epochs' ends (test scores) are not timed
            train_epoch(model, loader, optimizer, self.cfg, gen, self.device,
                        epoch * len(loader), epochs * len(loader), "bench pre-training",
                        clock=clock)
        return clock.summary(self.warmup, self.cfg.pretrain.batch_size)

    def pipeline_adapt(self, strategy: str) -> dict:

        spec = resolve(strategy)
        a = self.cfg.adapt
        steps = len(self.scene.adapt) // a.batch_size
        if steps == 0:
            raise ValueError(f"{self.scene.scene} has {len(self.scene.adapt)} adaptation frames, "
                             f"fewer than a batch of {a.batch_size}")
        epochs = math.ceil((self.warmup + self.iterations) / steps)
        # URMA trains for urma.epochs
        short = a.model_copy(update={"epochs": epochs, "urma": a.urma.model_copy(
            update={"epochs": epochs})})
        cfg = self.cfg.model_copy(update={"adapt": short})
        with warnings.catch_warnings():  # "no loggers": its metrics are computed, not logged
            warnings.simplefilter("ignore", UserWarning)
            evaluator = default_evaluator()
        ctx = StrategyContext(cfg=cfg, device=self.device, seed=0, evaluator=evaluator,
                              memory=self.memory, pretrain_data=self.memory)
        clock = StageClock(self.device)
        experience = scene_experience(self.scene.adapt.images, self.scene.adapt.labels,
                                      self.scene.scene)
        with warnings.catch_warnings():  # Avalanche's own deprecations, once per step
            warnings.simplefilter("ignore", DeprecationWarning)
            adapt(self._model(), experience, spec, ctx, oracle_frames=self.scene,
                  instrument=_instrument(clock))
        samples = a.batch_size + (self.replayed() if spec.needs_memory else 0)
        return clock.summary(self.warmup, samples)
