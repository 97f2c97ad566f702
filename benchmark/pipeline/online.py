"""The online protocol (``protocol: online``): a scene's adaptation frames arrive in trajectory
order, ``online.chunk`` at a time, and for each chunk

1. the current network predicts it, and those predictions are scored: the *prequential* score,
   the accuracy the robot had while it adapted (stream ``online``, one row per chunk, ``step``
   = the frames seen so far; stream ``prequential``: the whole stream at once);
2. its frames and their predictions are fused in the maps of their sequences, which are then
   finished again, ready to render (for a strategy that trains on map pseudo-labels;
   test-time adaptation needs no map);
3. the strategy adapts: a map strategy for ``online.steps`` steps on the pseudo-labels rendered
   from the maps for a seeded draw of the frames seen so far (the replay memory works as
   offline); a test-time-adaptation template (:mod:`scenecl.strategies.test_time`) on the
   chunk itself, unlabelled; ``frozen`` not at all.

Then the final network is scored on the scene's test frames and on generalization, as offline.
The chunks are Avalanche's online stream (:func:`avalanche.benchmarks.scenarios.online.
split_online_stream`) of the scene's experience, in order. A job is the whole stream of one
scene: a killed job is redone from its first chunk, with the same numbers.
"""

from __future__ import annotations

import time
import warnings
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from avalanche.benchmarks.scenarios.online import OnlineCLExperience, split_online_stream
from torch import nn

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.frames import SceneFrames
from scenecl.benchmark.data.reader import RGBDSequence
from scenecl.benchmark.data.splits import FrameRef
from scenecl.benchmark.errors import ConfigError
from scenecl.benchmark.metrics.confusion import ConfusionMatrix
from scenecl.benchmark.metrics.plugin import default_evaluator
from scenecl.benchmark.models.inference import inference_copy
from scenecl.benchmark.models.prediction import predict
from scenecl.benchmark.pipeline.experience import scene_experience
from scenecl.benchmark.pipeline.measurement import (
    ONLINE,
    ONLINE_TIMINGS,
    PRED,
    PREQUENTIAL,
    Measurement,
)
from scenecl.mapping import apply_fallback, scale_intrinsics
from scenecl.mapping.backend import LabelMapper, build_mapper
from scenecl.strategies.base import CostMeter, StrategyContext
from scenecl.strategies.spec import LAST, StrategySpec
from scenecl.strategies.test_time import TestTimeTemplate

# the cost per frame (ms) of each step, machine-dependent; adapt includes rendering the
# pseudo-labels of the frames drawn
STAGES = ONLINE_TIMINGS


def check_chunk(cfg: Config, scene: str, adapt: list[FrameRef]) -> None:
    """``online.chunk`` must not exceed any sequence's adaptation frames (a ConfigError)."""
    if cfg.protocol != "online":
        return
    counts = Counter(r.scene_dir for r in adapt)
    seq, n = min(counts.items(), key=lambda kv: kv[1])
    if cfg.online.chunk > n:
        raise ConfigError(f"online.chunk {cfg.online.chunk} is larger than sequence "
                          f"{Path(seq).name} of "
                          f"{scene}, which has {n} adaptation frames; choose online.chunk ≤ {n}")


def online_recipe(cfg: Config) -> Config:
    """The config a map strategy trains with online: one pass over each draw, at the constant
    learning rate ``online.lr`` (the 1cycle's three points all at it; None: ``adapt.lr_end``)."""
    lr = cfg.online.lr if cfg.online.lr is not None else cfg.adapt.lr_end
    adapt = cfg.adapt.model_copy(update={"lr_start": lr, "lr_max": lr, "lr_end": lr,
                                         "epochs": 1})
    return cfg.model_copy(update={"adapt": adapt})


@dataclass
class StreamMaps:
    """The maps of a scene's sequences, growing as the frames arrive, and the pseudo-labels
    rendered from them. After each chunk the maps it added to are finished again (the TSDF
    meshed, its ray caster rebuilt); the labels of frames whose sequence has ended are kept."""

    frames: SceneFrames
    cfg: Config
    mappers: dict[str, LabelMapper] = field(default_factory=dict)
    done: dict[int, np.ndarray] = field(default_factory=dict)  # frame → labels, map final

    def __post_init__(self) -> None:
        self.size = tuple(self.frames.adapt.images.shape[1:3])
        self.sequences: dict[str, RGBDSequence] = {}
        assert self.frames.reader is not None  # benchmark scenes have readers
        for r in self.frames.adapt.refs:
            if r.scene_dir not in self.sequences:
                self.sequences[r.scene_dir] = self.frames.reader.sequence(r.scene_dir)

    def integrate(self, frames: range, labels: np.ndarray) -> None:
        """Fuse the adaptation frames ``frames`` with their ``labels`` (NYU40 ids), then finish
        the maps they went into, ready to render."""
        a = self.frames.adapt
        dirty = set()
        for i, lab in zip(frames, labels, strict=True):
            seq = a.refs[i].scene_dir
            s = self.sequences[seq]
            mapper = self.mappers.get(seq)
            if mapper is None:
                mapper = self.mappers[seq] = build_mapper(self.cfg.mapping)
            k_label = scale_intrinsics(s.intrinsic_color, s.color_size, self.size)
            mapper.integrate(s.depth(a.refs[i].name), s.intrinsic_depth, a.poses[i], lab,
                             k_label)
            dirty.add(seq)
        for seq in sorted(dirty):
            self.mappers[seq].finish()

    def labels(self, frames: np.ndarray, fallback: np.ndarray, seen: int) -> np.ndarray:
        """Pseudo-labels of the adaptation ``frames`` (indices), rendered from the maps after
        ``seen`` frames; undefined pixels take ``fallback[i]`` (``mapping.fallback``)."""
        a = self.frames.adapt
        current = a.refs[seen - 1].scene_dir  # the sequence still being mapped
        out = np.empty((len(frames), *self.size), np.uint8)
        for j, i in enumerate(frames):
            if i in self.done:
                out[j] = self.done[i]
                continue
            seq = a.refs[i].scene_dir
            s = self.sequences[seq]
            k_label = scale_intrinsics(s.intrinsic_color, s.color_size, self.size)
            lab, _ = self.mappers[seq].render(a.poses[i], k_label, self.size)
            out[j] = apply_fallback(lab, fallback[i], self.cfg.mapping.fallback)
            if seq != current:
                self.done[i] = out[j]
        return out


@dataclass
class OnlineResult:
    """What the stream measured, the network it ended with, and its cost."""

    measurements: list[Measurement]
    model: nn.Module
    cost: dict
    labels: np.ndarray | None  # the pseudo-labels of every frame at the end (scene memory)


class Learner:
    """How one strategy meets the stream: predict a chunk, see its frames, adapt."""

    def __init__(self, cfg: Config, spec: StrategySpec, model: nn.Module, frames: SceneFrames,
                 ctx: StrategyContext, seed: int):
        self.cfg, self.spec, self.model, self.frames = cfg, spec, model, frames
        self.meter = CostMeter()
        self.rng = np.random.default_rng(seed)
        self.template = None
        if spec.adapts:
            ctx.plugins = [*ctx.plugins, self.meter]
            self.template = spec.build(model, ctx)
        self.tta = self.template if isinstance(self.template, TestTimeTemplate) else None
        self.maps = StreamMaps(frames, cfg) if spec.targets in ("pseudo", "gt_pseudo") else None
        self.predicted = np.zeros_like(frames.adapt.labels)
        self.net: nn.Module | None = None

    def predict(self, chunk: slice) -> np.ndarray:
        images = self.frames.adapt.images[chunk]
        if self.tta is not None:
            pred = self.tta.predict_frames(images)
        else:
            if self.net is None:  # one inference copy until the network changes
                self.net = inference_copy(self.model)
            pred = predict(self.net, images, 16)
        self.predicted[chunk] = pred
        return pred

    def see(self, chunk: range) -> None:
        """Fuse the chunk's frames in the maps: with the predictions (ground truth for the
        GT-Pse oracle)."""
        if self.maps is None:
            return
        source = self.frames.adapt.labels if self.spec.targets == "gt_pseudo" else self.predicted
        self.maps.integrate(chunk, source[chunk.start:chunk.stop])

    def targets(self, frames: np.ndarray, seen: int) -> np.ndarray:
        if self.spec.targets == "ground_truth":
            return self.frames.adapt.labels[frames]
        assert self.maps is not None
        fallback = self.predicted if self.spec.targets == "pseudo" else \
            np.zeros_like(self.predicted)
        return self.maps.labels(frames, fallback, seen)

    def adapt(self, chunk_experience: OnlineCLExperience, seen: int) -> None:
        if self.template is None:
            return
        self.net = None
        if self.tta is not None:
            self.tta.train(chunk_experience)
            return
        a = self.cfg.adapt
        draw = np.sort(self.rng.choice(seen, self.cfg.online.steps * a.batch_size))
        images = self.frames.adapt.images[draw]
        exp = scene_experience(images, self.targets(draw, seen), self.frames.scene)
        self.template.train(exp, drop_last=True)

    def final_model(self) -> nn.Module:
        final = getattr(self.template, "final_model", None)
        return final() if final is not None else self.model

    def final_labels(self) -> np.ndarray | None:
        n = len(self.frames.adapt)
        if self.spec.targets == "ground_truth":
            return self.frames.adapt.labels
        if self.maps is None:
            return None
        return self.targets(np.arange(n), n)


def run_stream(cfg: Config, spec: StrategySpec, model: nn.Module, frames: SceneFrames,
               ctx: StrategyContext, seed: int, step: int = 0,
               keep_labels: bool = False) -> OnlineResult:
    """The online stream of one scene (see the module docstring): the prequential
    measurements, the network it ends with and the cost per frame."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "no loggers"
        ctx.evaluator = default_evaluator()  # per-chunk training metrics stay out of MLflow
    if not spec.adapts or spec.targets == "unlabelled":
        learner_cfg = cfg
    else:
        learner_cfg = online_recipe(cfg)
        ctx.cfg = learner_cfg
    learner = Learner(learner_cfg, spec, model, frames, ctx, seed)
    a = frames.adapt
    unlabelled = np.zeros_like(a.labels)  # what test-time adaptation trains on: no labels
    stream = split_online_stream([scene_experience(a.images, unlabelled, frames.scene)],
                                 cfg.online.chunk, shuffle=False)

    def clock() -> float:  # after the device's queued work: each stage gets its own time
        if ctx.device.type == "cuda":
            torch.cuda.synchronize(ctx.device)
        return time.perf_counter()

    whole = ConfusionMatrix()
    ms: list[Measurement] = []
    ms_each = dict.fromkeys(STAGES, 0.0)
    seen = 0
    for chunk_exp in stream:
        chunk = range(seen, seen + len(chunk_exp.dataset))
        seen = chunk.stop
        t0 = clock()
        pred = learner.predict(slice(chunk.start, chunk.stop))
        t1 = clock()
        learner.see(chunk)
        t2 = clock() if learner.maps is not None else t1  # no map: no time, not 0.01 of noise
        learner.adapt(chunk_exp, seen)
        t3 = clock() if learner.template is not None else t2
        for k, dt in zip(STAGES, (t1 - t0, t2 - t1, t3 - t2), strict=True):
            ms_each[k] += dt * 1e3
        cm = ConfusionMatrix().update(pred, a.labels[chunk.start:chunk.stop])
        whole.merge(cm)
        ms.append(_row(spec, ONLINE, frames.scene, cm, seen, step))
    ms.append(_row(spec, PREQUENTIAL, frames.scene, whole, seen, step))
    cost = {"grad_steps": learner.meter.steps, "samples_seen": learner.meter.samples,
            **{k: round(v / seen, 2) for k, v in ms_each.items()}}
    labels = learner.final_labels() if keep_labels else None
    return OnlineResult(ms, learner.final_model(), cost, labels)


def _row(spec: StrategySpec, stream: str, scene: str, cm: ConfusionMatrix, seen: int,
         step: int) -> Measurement:
    """A prequential measurement; ``step``: the frames seen (per chunk), or, in a sequential
    run's whole-stream row, the scene's position."""
    # a chunk may have no labelled pixel (scores 0, pixels 0); the whole stream must have some
    scores = cm.compute(what=f"the {stream} predictions of {scene}" if stream == PREQUENTIAL
                        else None)
    return Measurement(spec.name, 1, PRED, LAST, stream, scene, scores,
                       step=seen if stream == ONLINE else step)


