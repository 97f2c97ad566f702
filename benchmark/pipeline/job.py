"""A job of a benchmark run, and the plan: the DAG of jobs.

A job is one (strategy, scene, round, seed) adaptation, or the reference job of a scene
(strategy :data:`PRETRAINED`: 1-Pred, 1-Pse, GT-Pse). :func:`run_job` is a pure function of the
resolved config, the job and its input checkpoints to its measurements, output checkpoint and
artifacts: nothing is shared with other jobs but files, which is what lets an executor run it in
another process or on another machine.

The plan: pre-training first (done before planning); per scene, the reference job and round 1 of
every strategy start from the pre-trained network; round k+1 starts from round k; in the
sequential protocol, scene k starts from the last round of scene k−1 (a chain per strategy and
seed).
"""

from __future__ import annotations

import resource
import time
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.utils.data import Dataset

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.cache import merge_issues
from scenecl.benchmark.data.frames import FrameStore, SceneFrames
from scenecl.benchmark.files import save_npz_atomic
from scenecl.benchmark.home import project_path
from scenecl.benchmark.metrics.plugin import default_evaluator
from scenecl.benchmark.models.checkpoint import model_from_checkpoint, save_checkpoint, weights_hash
from scenecl.benchmark.models.inference import inference_copy
from scenecl.benchmark.models.prediction import predict
from scenecl.benchmark.pipeline.adaptation import adapt
from scenecl.benchmark.pipeline.evaluation import EvalStream, evaluate, pseudo_label_measurements
from scenecl.benchmark.pipeline.experience import scene_experience, segmentation_dataset
from scenecl.benchmark.pipeline.labelling import GROUND_TRUTH_SOURCE, PseudoLabels, label_scene
from scenecl.benchmark.pipeline.measurement import GROUND_TRUTH, PRETRAINED, Measurement
from scenecl.benchmark.pipeline.online import run_stream
from scenecl.benchmark.runtime.device import seed_everything
from scenecl.strategies.base import StrategyContext
from scenecl.strategies.registry import resolve
from scenecl.strategies.replay import draw_memory
from scenecl.strategies.spec import LAST, StrategySpec

FIGURE_FRAMES = (0.1, 0.4, 0.6, 0.9)  # positions of the adaptation frames shown in figures


@dataclass(frozen=True)
class Job:
    strategy: str
    scene: str
    round: int
    seed: int

    @property
    def id(self) -> str:
        safe = self.strategy.replace(":", "-")
        return f"{safe}__{self.scene}__r{self.round}__s{self.seed}"

    @property
    def tags(self) -> dict[str, str]:
        return {k: str(v) for k, v in asdict(self).items()}

    @property
    def is_reference(self) -> bool:
        return self.strategy == PRETRAINED

    @property
    def seed_value(self) -> int:
        """The job's RNG seed: fixed by the run's seed and the job's identity."""
        return (self.seed * 1_000_003 + zlib.crc32(self.id.encode())) % 2**31


class Plan(list[Job]):
    """The jobs of a run, each after the job it starts from, and that job: ``after[job]``
    (None: the pre-trained network), computed once here for the executors and the records."""

    def __init__(self, jobs: list[Job], after: dict[Job, Job | None]):
        super().__init__(jobs)
        self.after = after


def plan(cfg: Config, specs: dict[str, StrategySpec]) -> Plan:
    """All jobs, each after the job it starts from (:func:`dependency`). Per seed: the reference
    job of every scene, then the adaptation jobs."""
    jobs = []
    scenes = cfg.data.scenes
    for seed in cfg.seeds:
        jobs += [Job(PRETRAINED, scene, 0, seed) for scene in scenes]
        if not cfg.chained:
            pairs = [(scene, s) for scene in scenes for s in specs]
        else:
            pairs = [(scene, s) for s in specs for scene in scenes]
        for scene, s in pairs:
            jobs += [Job(s, scene, r, seed) for r in range(1, specs[s].rounds(cfg) + 1)]
    return Plan(jobs, {job: dependency(cfg, specs, job) for job in jobs})


def dependency(cfg: Config, specs: dict[str, StrategySpec], job: Job) -> Job | None:
    """The job whose checkpoint ``job`` starts from; None = the pre-trained network."""
    if job.is_reference:
        return None
    if job.round > 1:
        return Job(job.strategy, job.scene, job.round - 1, job.seed)
    k = cfg.data.scenes.index(job.scene)
    if cfg.chained and k > 0:
        before = cfg.data.scenes[k - 1]
        return Job(job.strategy, before, specs[job.strategy].rounds(cfg), job.seed)
    return None


@dataclass
class JobInputs:
    """The files a job reads: the pre-trained network, the checkpoint it starts from (the
    pre-trained one for round 1), and, for sequential replay, the pseudo-labelled samples that
    earlier scenes' jobs kept (:attr:`JobResult.scene_memory`)."""

    pretrained: Path
    start: Path
    scene_memory: list[Path] = field(default_factory=list)


@dataclass
class JobOutputs:
    """Where a job writes: its checkpoint and its kept scene memory."""

    checkpoint: Path
    scene_memory: Path


@dataclass
class JobResult:
    measurements: list[Measurement]
    labelled_by: str | None = None  # weights hash of the network whose labels it trained on
    checkpoint: Path | None = None
    scene_memory: Path | None = None
    figures: dict[str, dict[str, np.ndarray]] = field(default_factory=dict)  # npz → arrays
    summaries: dict = field(default_factory=dict)  # pseudo-label scores and mapping statistics
    data_issues: dict = field(default_factory=dict)  # {sequence: {issue: count}} of its frames


@dataclass
class JobEnv:
    """What a process lends its jobs: the device, the frames (memoised, read-only), and the
    Avalanche loggers of the job's MLflow run (none: no tracking)."""

    device: torch.device
    frames: FrameStore
    loggers: list = field(default_factory=list)  # Avalanche loggers of the job's MLflow run


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def figure_frames(frames: SceneFrames) -> list[int]:
    return [int(f * (len(frames.adapt) - 1)) for f in FIGURE_FRAMES]


def figure_key(kind: str, strategy: str, round: int) -> str:
    """Array names in figure data: ``pred:replay:1`` (the report names them)."""
    return f"{kind}:{strategy}:{round}"


def eval_streams(cfg: Config, job: Job, env: JobEnv) -> list[EvalStream]:
    """The scene's test frames (every scene's, after a sequential adaptation step: a row of the
    accuracy matrix) and the pre-training test split."""
    scenes = cfg.data.scenes if cfg.chained and not job.is_reference else [job.scene]
    streams = []
    for s in scenes:
        test = env.frames.scene(s).test
        streams.append(EvalStream("test", s, test.images, test.labels, test.key))
    pool = env.frames.pretrain("test")
    streams.append(EvalStream("pretrain_test", "pretrain", pool.images, pool.labels, pool.key))
    return streams


def scores_cache(cfg: Config) -> Path:
    """Where networks' scores are cached (:func:`evaluate`)."""
    return project_path(cfg.data.cache_dir) / "scores"


def label_with(cfg: Config, frames: SceneFrames, model: nn.Module | None,
               device: torch.device) -> PseudoLabels:
    """Pseudo-labels of the scene fused from ``model``'s predictions (``model=None``: from
    ground truth)."""

    cache = project_path(cfg.data.cache_dir) / "pseudo"
    if model is None:
        return label_scene(frames, None, cfg.mapping, cache, GROUND_TRUTH_SOURCE)
    net = inference_copy(model)
    return label_scene(frames, lambda x: predict(net, x, 16, device), cfg.mapping, cache,
                       weights_hash(model))


def training_labels(cfg: Config, spec: StrategySpec, frames: SceneFrames, model: nn.Module,
                    device: torch.device) -> PseudoLabels | None:
    """The pseudo-labels a job trains on (:attr:`StrategySpec.targets`): fused from the network
    it starts from, or from ground truth (GT-Pse); None: it trains on ground truth itself."""
    if spec.targets == "ground_truth":
        return None
    return label_with(cfg, frames, model if spec.targets == "pseudo" else None, device)


def run_job(cfg: Config, job: Job, inputs: JobInputs, outputs: JobOutputs,
            env: JobEnv) -> JobResult:
    """Run one job (seeded by its identity) and return what it measured and made."""

    t0 = time.perf_counter()
    seed_everything(job.seed_value)
    if job.is_reference:
        result = reference_job(cfg, job, inputs, env)
    elif cfg.protocol == "online":
        result = online_job(cfg, job, inputs, outputs, env)
    else:
        result = adapt_scene(cfg, job, inputs, outputs, env)
    frames = env.frames.scene(job.scene)
    result.data_issues = merge_issues(frames.adapt, frames.test)
    wall = round(time.perf_counter() - t0, 2)
    for i, m in enumerate(result.measurements):  # the job's wall time and peak memory
        cost = {"wall_s": wall, "peak_rss_mb": round(peak_rss_mb(), 1)} | m.cost
        result.measurements[i] = Measurement(**{**asdict(m), "cost": cost})
    return result


def _load(cfg: Config, path: Path, device: torch.device) -> nn.Module:

    model, _ = model_from_checkpoint(path, device, cfg.model, cfg.data.image_size)
    return model


def reference_job(cfg: Config, job: Job, inputs: JobInputs, env: JobEnv) -> JobResult:
    """1-Pred (test + generalization), 1-Pse and GT-Pse of a scene."""

    model = _load(cfg, inputs.pretrained, env.device)
    frames = env.frames.scene(job.scene)
    n = {"train_frames": len(frames.adapt), "test_frames": len(frames.test)}
    ms = evaluate(model, eval_streams(cfg, job, env), strategy=PRETRAINED, round=0,
                  selection=LAST, device=env.device, cost=n, cache_dir=scores_cache(cfg))
    pl = label_with(cfg, frames, model, env.device)
    gt = label_with(cfg, frames, None, env.device)
    ms += pseudo_label_measurements(pl, strategy=PRETRAINED, round=0, scene=job.scene, cost=n)
    ms += pseudo_label_measurements(gt, strategy=GROUND_TRUTH, round=0, scene=job.scene, cost=n)
    idx = figure_frames(frames)
    figures = {
        "qualitative": {
            "images": frames.adapt.images[idx], "gt": frames.adapt.labels[idx],
            figure_key("pred", PRETRAINED, 0): predict(model, frames.adapt.images[idx], 16,
                                                       env.device),
            figure_key("pse", PRETRAINED, 0): pl.adapt[idx],
            figure_key("pse", GROUND_TRUTH, 0): gt.adapt[idx],
        },
        **_consistency(pl, idx[0], PRETRAINED, 0),
    }  # fmt: skip
    summaries = {k: {"scores": v.scores, "summary": v.summary}
                 for k, v in ((PRETRAINED, pl), (GROUND_TRUTH, gt))}
    return JobResult(ms, labelled_by=None, figures=figures, summaries=summaries)


def _consistency(pl: PseudoLabels, view: int, strategy: str, round: int) -> dict:
    """The multi-view consistency figure's data, ``{"consistency": ...}``: voxel confidences of
    the map, and the rendered confidence at one adaptation pose. Nothing (``{}``) for a mapping
    backend without class evidence: it has no voxel confidences to draw."""
    if len(pl.voxel_confidence) == 0:
        return {}
    return {"consistency": {figure_key("conf", strategy, round): pl.voxel_confidence,
                            figure_key("view", strategy, round): pl.confidence[view]}}


def adapt_scene(cfg: Config, job: Job, inputs: JobInputs, outputs: JobOutputs,
                env: JobEnv) -> JobResult:
    """One adaptation job, top to bottom: label the scene with the network it starts from,
    adapt on the pseudo-labels (an oracle: on its ground-truth targets), score every checkpoint
    selection, save, label again."""

    spec = resolve(job.strategy)
    model = _load(cfg, inputs.start, env.device)
    frames = env.frames.scene(job.scene)
    pl = training_labels(cfg, spec, frames, model, env.device)
    targets = frames.adapt.labels if pl is None else pl.adapt
    ms: list[Measurement] = []
    pretrain_data, pretrain_bytes = pretrain_memory(cfg, env)
    memory, memory_bytes = replay_memory(cfg, inputs, pretrain_data, pretrain_bytes)
    ctx = _context(cfg, job, env, memory if spec.needs_memory else None, pretrain_data)
    adapted = adapt(model, scene_experience(frames.adapt.images, targets, job.scene), spec,
                    ctx, oracle_frames=frames)
    cost = {**adapted.cost, "memory_bytes": memory_bytes if spec.needs_memory else 0,
            "train_frames": len(frames.adapt), "test_frames": len(frames.test)}
    step = cfg.data.scenes.index(job.scene) if cfg.chained else 0
    for selection in spec.selections[::-1]:  # the saved (first) selection is evaluated last
        model.load_state_dict(adapted.states[selection])
        ms += evaluate(model, eval_streams(cfg, job, env), strategy=job.strategy,
                       round=job.round, selection=selection, device=env.device, step=step,
                       cost=cost, cache_dir=scores_cache(cfg))
    save_checkpoint(outputs.checkpoint, model, cfg.model, cfg.data.image_size,
                    config=cfg.to_dict(), epoch=job.round,
                    metrics={m.stream: m.scores["accuracy"] for m in ms})
    if job.round > 1:  # round 1: the reference job's. After the networks' rows: the runner
        assert pl is not None  # later rounds (map_rounds) train on a map's labels
        ms += pseudo_label_measurements(  # reads a job's cost from its first network row
            pl, strategy=job.strategy, round=job.round - 1, scene=job.scene)
    kept = keep_scene_memory(cfg, job, spec, frames, targets, outputs.scene_memory)
    final = None
    if spec.map_rounds and job.round == spec.rounds(cfg):  # (R+1)-Pse of the final network
        final = label_with(cfg, frames, model, env.device)
        ms += pseudo_label_measurements(final, strategy=job.strategy, round=job.round,
                                        scene=job.scene)
    return JobResult(ms, labelled_by=pl.source if pl else None, checkpoint=outputs.checkpoint,
                     scene_memory=kept, figures=_figures(job, spec, frames, model, pl, final,
                                                         env.device))


def online_job(cfg: Config, job: Job, inputs: JobInputs, outputs: JobOutputs,
               env: JobEnv) -> JobResult:
    """One scene's online stream (:mod:`scenecl.benchmark.pipeline.online`), then the final
    network's scores on the test frames and on generalization."""

    spec = resolve(job.strategy)
    model = _load(cfg, inputs.start, env.device)
    frames = env.frames.scene(job.scene)
    pretrain_data, pretrain_bytes = pretrain_memory(cfg, env)
    memory, memory_bytes = replay_memory(cfg, inputs, pretrain_data, pretrain_bytes)
    ctx = _context(cfg, job, env, memory if spec.needs_memory else None, pretrain_data)
    # CoTTA restores towards the pre-trained weights: the start's, unless scenes are chained
    if inputs.start != inputs.pretrained:
        ctx.source_state = _load(cfg, inputs.pretrained, env.device).state_dict()
    step = cfg.data.scenes.index(job.scene) if cfg.chained else 0
    stream = run_stream(cfg, spec, model, frames, ctx, job.seed_value, step,
                        keep_labels=_keeps_memory(cfg, job, spec))
    cost = {**stream.cost, "memory_bytes": memory_bytes if spec.needs_memory else 0,
            "train_frames": len(frames.adapt), "test_frames": len(frames.test)}
    final = stream.model
    ms = evaluate(final, eval_streams(cfg, job, env), strategy=job.strategy, round=job.round,
                  selection=LAST, device=env.device, step=step, cost=cost,
                  cache_dir=scores_cache(cfg))
    ms += [Measurement(**{**asdict(m), "cost": cost}) for m in stream.measurements]
    save_checkpoint(outputs.checkpoint, final, cfg.model, cfg.data.image_size,
                    config=cfg.to_dict(), epoch=job.round,
                    metrics={m.stream: m.scores["accuracy"] for m in ms})
    kept = None
    if stream.labels is not None:
        kept = keep_scene_memory(cfg, job, spec, frames, stream.labels, outputs.scene_memory)
    return JobResult(ms, labelled_by=None, checkpoint=outputs.checkpoint, scene_memory=kept)


def _figures(job: Job, spec: StrategySpec, frames: SceneFrames, model: nn.Module,
             start: PseudoLabels | None, final: PseudoLabels | None,
             device: torch.device) -> dict:
    """The figures' data of an adaptation job: the map fused from the round-1 network's
    predictions (consistency), and the primary strategy's round-1 predictions (qualitative)."""

    figures: dict[str, dict[str, np.ndarray]] = {}
    idx = figure_frames(frames)
    round1 = start if job.round == 2 else final if job.round == 1 else None
    if round1 is not None:
        figures |= _consistency(round1, idx[0], job.strategy, 1)
    if spec.primary and job.round == 1:
        figures["qualitative"] = {figure_key("pred", job.strategy, 1): predict(
            model, frames.adapt.images[idx], 16, device)}
    return figures


def _context(cfg: Config, job: Job, env: JobEnv, memory: Dataset | None,
             pretrain_data: Dataset) -> StrategyContext:

    return StrategyContext(cfg=cfg, device=env.device, seed=job.seed_value,
                           evaluator=default_evaluator(env.loggers), memory=memory,
                           pretrain_data=pretrain_data)


# -- replay memory ---------------------------------------------------------------------------
def pretrain_memory(cfg: Config, env: JobEnv) -> tuple[Dataset, int]:
    """N_M pre-training frames with ground truth, the same in every job of a run: the replay
    memory, and the data that primes regularisers (LwF, EWC) with the pre-training task."""

    pool = env.frames.pretrain("train")
    idx = draw_memory(len(pool), cfg.adapt.replay, seed=0)
    images, labels = pool.images[idx], pool.labels[idx]
    return segmentation_dataset(images, labels), images.nbytes + labels.nbytes


def replay_memory(cfg: Config, inputs: JobInputs, memory: Dataset,
                  nbytes: int) -> tuple[Dataset, int]:
    """The pre-training ``memory`` (of ``nbytes``) plus, in the sequential protocol, up to
    ``replay.scene_memory_size`` pseudo-labelled samples kept by earlier scenes' jobs."""
    from avalanche.benchmarks.utils import concat_datasets


    slots = cfg.adapt.replay.scene_memory_size
    if not inputs.scene_memory or not slots:
        return memory, nbytes
    parts = [memory]
    n = slots // len(inputs.scene_memory)
    for path in inputs.scene_memory:
        with np.load(path) as z:
            images, labels = z["images"][:n], z["labels"][:n]
        parts.append(segmentation_dataset(images, labels))
        nbytes += images.nbytes + labels.nbytes
    return concat_datasets(parts), nbytes


def _keeps_memory(cfg: Config, job: Job, spec: StrategySpec) -> bool:
    """Whether the job keeps samples of its scene for the scenes adapted after it."""
    return (cfg.chained and spec.needs_memory and cfg.adapt.replay.scene_memory_size > 0
            and job.round == spec.rounds(cfg))


def keep_scene_memory(cfg: Config, job: Job, spec: StrategySpec, frames: SceneFrames,
                      labels: np.ndarray, path: Path) -> Path | None:
    """Sequential replay: keep a seeded random subset of this scene's samples with the
    ``labels`` it trained on (any prefix is a random subset) for the scenes adapted later."""

    if not _keeps_memory(cfg, job, spec):
        return None
    slots = cfg.adapt.replay.scene_memory_size
    rng = np.random.default_rng(job.seed_value)
    idx = rng.permutation(len(frames.adapt))[:slots]
    save_npz_atomic(path, compressed=False, images=frames.adapt.images[idx],
                    labels=labels[idx])
    return path
