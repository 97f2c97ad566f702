"""``scenecl pretrain``: supervised pre-training on the pre-training pool.

Adam, polynomial learning-rate decay per step (``pretrain.lr`` → ``lr_end`` with ``poly_power``
over ``schedule_epochs`` or ``epochs``), the shared augmentation, and a test of the pool's held-out
scenes after every epoch. The result is cached by a hash of everything that changes it, at
``<cache_dir>/pretrain/<hash>/model.pt``; ``last.pt`` is written after each epoch, and a killed
run continues from it. The commands log its metrics to the project's MLflow store (a run tagged
``scenecl.kind = pretrain``, linked from the benchmark runs that use the network); a script's
:func:`ensure_pretrained` logs only where it is given a tracking URI.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.data import DataLoader

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.augment import augment
from scenecl.benchmark.data.cache import FrameArrays, load_frames
from scenecl.benchmark.data.datasets import IGNORE_INDEX, SegmentationDataset
from scenecl.benchmark.data.reader import open_reader
from scenecl.benchmark.data.splits import pretrain_split
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.files import file_lock
from scenecl.benchmark.home import project_path
from scenecl.benchmark.models.checkpoint import (
    CorruptCheckpointError,
    check_compatible,
    load_checkpoint,
    load_weights,
    save_checkpoint,
)
from scenecl.benchmark.models.inference import inference_copy
from scenecl.benchmark.models.prediction import score_model
from scenecl.benchmark.models.pretrained import for_seed, pretrain_key, pretrained_path
from scenecl.benchmark.models.registry import build_model
from scenecl.benchmark.runtime.device import configure_threads, resolve_device, seed_everything
from scenecl.benchmark.runtime.progress import Progress
from scenecl.benchmark.runtime.stage_clock import NO_CLOCK, Clock
from scenecl.benchmark.tracking import tracker as tracking

log = logging.getLogger(__name__)
T = TypeVar("T")

EVAL_BATCH = 16
SHOW_LOSS_EVERY = 25  # steps between the progress bar's loss readings
SCORES = ("accuracy", "miou", "mean_class_accuracy")


def poly_lr(step: int, total: int, lr: float, lr_end: float, power: float) -> float:
    """``lr`` decaying polynomially to ``lr_end`` at ``total`` steps (constant afterwards)."""
    frac = min(step, total) / max(total, 1)
    return (lr - lr_end) * (1.0 - frac) ** power + lr_end


# -- MLflow -----------------------------------------------------------------------------------
class PretrainRun:
    """The MLflow run of a pre-training in the store at ``uri`` (the commands': the project's,
    ``tracking.uri``, default ``<runs_dir>/mlflow.db``), tagged ``scenecl.kind = pretrain``;
    the runs that use the network link to it (tag ``scenecl.pretrain_run_id``). Every call is
    retried as a benchmark run's (:func:`tracking.retried`): a store that stays down stops the
    pre-training with one line, and the rerun resumes it from its last epoch."""

    def __init__(self, uri: str, cfg: Config, key: str, run_id: str | None):
        self.uri = uri
        self.client = tracking.client(self.uri, cfg.executor.wait_timeout_s)
        exp_id = self._call("open the experiment", tracking.experiment_id, self.client,
                            cfg.tracking.experiment or tracking.EXPERIMENT,
                            tracking.local_artifacts(self.uri, cfg.runs_dir))
        if run_id is not None and not self._call("resume the pre-training's run", self._resume,
                                                 run_id):
            log.warning("MLflow run %s of the interrupted pre-training is gone; starting a new "
                        "one", run_id)
            run_id = None
        if run_id is None:
            run_id = self._call("create the pre-training's run", self._create, cfg, key, exp_id)
        self.run_id = run_id
        log.info("MLflow: %s run %s", self.uri, run_id)

    def _call(self, what: str, fn: Callable[..., T], *args: Any) -> T:
        return tracking.retried(self.uri, what, fn, *args)

    def _resume(self, run_id: str) -> bool:
        """Continue the interrupted run if it still exists."""
        from mlflow.exceptions import MlflowException

        try:
            self.client.update_run(run_id, status="RUNNING")
        except MlflowException as e:
            if e.error_code not in ("RESOURCE_DOES_NOT_EXIST", "INVALID_PARAMETER_VALUE",
                                    "INVALID_STATE"):
                raise  # the store did not answer: retried
            return False  # deleted: the store says so
        return True

    def _create(self, cfg: Config, key: str, exp_id: str) -> str:
        run = self.client.create_run(exp_id, run_name=f"pretrain-{key}", tags={
            "pretrain_key": key, "config": cfg.name, tracking.KIND_TAG: "pretrain",
            **tracking.source_tags("scenecl pretrain")})  # fmt: skip
        tracking.log_params(self.client, run.info.run_id, {
            "data": cfg.data.model_dump(mode="json"),
            "model": cfg.model.model_dump(mode="json"),
            "pretrain": cfg.pretrain.model_dump(mode="json"),
        })  # fmt: skip
        return run.info.run_id

    def log(self, metrics: dict, step: int) -> None:
        self._call("log the pre-training's metrics", tracking.log_metrics, self.client,
                   self.run_id, metrics, step)

    def finish(self, checkpoint: Path) -> None:
        self._call("tag the pre-training's run", self.client.set_tag, self.run_id, "checkpoint",
                   str(checkpoint))
        self._call("end the pre-training's run", self.client.set_terminated, self.run_id)

    def killed(self) -> None:
        """Best effort, on the way out of a failed or stopped pre-training: its own error is the
        one to report."""
        try:
            self._call("mark the pre-training's run killed", self.client.set_terminated,
                       self.run_id, "KILLED")
        except tracking.TrackingError as e:
            log.warning("%s", e)


def mlflow_metrics(epoch: dict) -> dict[str, float]:
    """An epoch of the pre-training's history under the jobs' MLflow keys,
    ``<stream>/<metric>``: its test split's scores are the jobs' generalization column
    (``pretrain_test/accuracy``)."""
    return {"pretrain_train/loss": epoch["train_loss"], "pretrain_train/lr": epoch["lr"],
            "cost/epoch_seconds": epoch["epoch_seconds"],
            **{f"pretrain_test/{k}": epoch[f"test_{k}"] for k in SCORES}}


def load_pool(cfg: Config) -> tuple[FrameArrays, FrameArrays]:
    """(train, test) frames of the pre-training pool at the training resolution."""
    train_refs, test_refs = pretrain_split(cfg)
    reader = open_reader(cfg)
    args = (cfg.data.image_size, project_path(cfg.data.cache_dir), cfg.data.on_bad_frame)
    return (load_frames(reader, train_refs, *args, desc="pre-training frames"),
            load_frames(reader, test_refs, *args, desc="pre-training test frames"))


def segmentation_loss(model: nn.Module, images: torch.Tensor, targets: torch.Tensor, aux: bool,
                      aux_weight: float) -> torch.Tensor:
    if not aux:
        return F.cross_entropy(model(images), targets, ignore_index=IGNORE_INDEX)
    logits, aux_logits = model.forward_with_aux(images)  # type: ignore[operator]  # aux head
    loss = F.cross_entropy(logits, targets, ignore_index=IGNORE_INDEX)
    for a in aux_logits:
        loss = loss + aux_weight * F.cross_entropy(a, targets, ignore_index=IGNORE_INDEX)
    return loss


def source_test_scores(model: nn.Module, frames: FrameArrays, device: torch.device) -> dict:
    return score_model(inference_copy(model), frames.images, frames.labels, EVAL_BATCH,
                       device).compute()


def train_epoch(model: nn.Module, loader: DataLoader, optimizer: torch.optim.Optimizer,
                cfg: Config, gen: torch.Generator, device: torch.device, first_step: int,
                total_steps: int, desc: str,
                clock: Clock = NO_CLOCK) -> tuple[float, float]:
    """One pass over ``loader`` with per-step poly lr; returns (mean loss, last lr). ``clock``:
    a :class:`~scenecl.benchmark.runtime.stage_clock.StageClock` to time its stages."""
    pc = cfg.pretrain
    model.train()
    loss_sum, steps = torch.zeros((), dtype=torch.float64, device=device), 0
    bar = Progress(loader, desc=desc, leave=False)
    clock.start()
    for i, (images, targets) in enumerate(bar):
        lr = poly_lr(first_step + i, total_steps, pc.lr, pc.lr_end, pc.poly_power)
        for group in optimizer.param_groups:
            group["lr"] = lr
        images = images.to(device, non_blocking=True)
        targets = targets.to(device, non_blocking=True)
        clock.lap("data")
        images, targets = augment(images, targets, pc.augment, gen)
        clock.lap("augment")
        loss = segmentation_loss(model, images, targets, cfg.model.aux, cfg.model.aux_weight)
        clock.lap("forward")
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        clock.lap("backward")
        optimizer.step()
        clock.lap("step")
        loss_sum += loss.detach()
        steps += 1
        if steps % SHOW_LOSS_EVERY == 1:  # a host sync: not every step
            bar.set_postfix(loss=f"{loss.item():.3f}")
        clock.lap("metrics")
        clock.end_iteration()
    return float(loss_sum) / max(1, steps), lr


def pretrain_optimizer(model: nn.Module, cfg: Config) -> torch.optim.Optimizer:
    pc = cfg.pretrain
    # foreach: one fused update over all tensors (~1.5x faster step on CPU, CUDA's default)
    return torch.optim.Adam(model.parameters(), lr=pc.lr, weight_decay=pc.weight_decay,
                            foreach=True)


def pretrain_loader(frames: FrameArrays, cfg: Config, gen: torch.Generator,
                    device: torch.device) -> DataLoader:
    pc = cfg.pretrain
    # drop the last partial batch (a batch of 1 breaks batch norm) unless it is the only one
    return DataLoader(
        SegmentationDataset.from_frames(frames), batch_size=pc.batch_size, shuffle=True,
        generator=gen, drop_last=len(frames) >= pc.batch_size, num_workers=pc.num_workers,
        pin_memory=device.type == "cuda",
    )


def train(cfg: Config, out: Path, tracking_uri: str | None = None) -> Path:
    """Pre-train into ``out`` (resuming from ``out/last.pt``); returns ``out/model.pt``. The
    metrics go to the MLflow store at ``tracking_uri`` (with ``pretrain.log_mlflow``)."""
    pc = cfg.pretrain
    out.mkdir(parents=True, exist_ok=True)
    configure_threads()
    device = resolve_device(cfg.device)
    train_set, test_set = load_pool(cfg)
    if len(train_set) == 0 or len(test_set) == 0:
        raise UserError(f"pre-training pool under {project_path(cfg.data.root)} has "
                        f"{len(train_set)} train / {len(test_set)} test frames; need both")
    size = cfg.data.image_size
    key = pretrain_key(cfg)

    gen = seed_everything(pc.seed)
    model = build_model(cfg.model).to(device)
    optimizer = pretrain_optimizer(model, cfg)
    loader = pretrain_loader(train_set, cfg, gen, device)
    steps_per_epoch = len(loader)
    total_steps = (pc.schedule_epochs or pc.epochs) * steps_per_epoch

    start, history, run_id, scores = 0, [], None, None
    last = out / "last.pt"
    if last.is_file():
        ckpt = load_checkpoint(last, device)
        if ckpt["extra"].get("pretrain_key") != key:
            raise UserError(f"{last} belongs to another pre-training config; delete it")
        load_weights(model, ckpt, last)
        optimizer.load_state_dict(ckpt["optimizer"])
        gen.set_state(ckpt["extra"]["rng"])
        start, history = ckpt["epoch"], list(ckpt["extra"]["history"])
        run_id = ckpt["extra"].get("mlflow_run_id")
        log.info("resuming pre-training from %s (epoch %d of %d)", last, start, pc.epochs)
    uri = tracking_uri if pc.log_mlflow else None
    tracker = PretrainRun(uri, cfg, key, run_id) if uri else None

    log.info("pre-training %s on %d frames (%d test), %d epochs x %d steps, device %s",
             cfg.model.name, len(train_set), len(test_set), pc.epochs, steps_per_epoch, device)
    try:
        for epoch in range(start, pc.epochs):
            t0 = time.perf_counter()
            loss, lr = train_epoch(model, loader, optimizer, cfg, gen, device,
                                   epoch * steps_per_epoch, total_steps,
                                   f"pretrain epoch {epoch + 1}/{pc.epochs}")
            seconds = time.perf_counter() - t0
            scores = source_test_scores(model, test_set, device)
            metrics = {"train_loss": loss, "lr": lr, "epoch_seconds": seconds,
                       **{f"test_{k}": scores[k] for k in SCORES}}
            history.append(metrics)
            log.info("epoch %d/%d: loss %.4f, test accuracy %.4f, mIoU %.4f (%.0f s)",
                     epoch + 1, pc.epochs, loss, scores["accuracy"], scores["miou"], seconds)
            if tracker:
                tracker.log(mlflow_metrics(metrics), step=epoch + 1)
            save_checkpoint(
                last, model, cfg.model, size, config=cfg.to_dict(), metrics=metrics,
                epoch=epoch + 1, optimizer=optimizer,
                extra={"pretrain_key": key, "rng": gen.get_state(), "history": history,
                       "mlflow_run_id": tracker.run_id if tracker else None},
            )
    except BaseException:  # killed or failed: a rerun resumes from last.pt
        if tracker:
            tracker.killed()
        raise

    final = scores if scores is not None else source_test_scores(model, test_set, device)
    path = save_checkpoint(
        out / "model.pt", model, cfg.model, size, config=cfg.to_dict(),
        metrics={"source_test": final, "history": history}, epoch=pc.epochs,
        extra={"pretrain_key": key, "mlflow_run_id": tracker.run_id if tracker else None},
    )
    last.unlink(missing_ok=True)
    if tracker:
        tracker.finish(path)
    return path


def ensure_pretrained(cfg: Config, force: bool = False, seed: int = 0,
                      tracking_uri: str | None = None) -> Path:
    """Path of the pre-trained checkpoint of the run's ``seed``: ``model.pretrained_checkpoint``
    if set (checked against the config), else the cached result, training it first if missing.
    A training logs to the MLflow store at ``tracking_uri`` (the commands pass the project's);
    without one, as from a script, no store is made."""
    if cfg.model.pretrained_checkpoint:
        path = pretrained_path(cfg)
        if force:
            raise UserError("--force retrains the cached network; model.pretrained_checkpoint "
                            f"is set to {path}: unset it to pre-train")
        check_compatible(load_checkpoint(path), path, cfg.model, cfg.data.image_size)
        return path
    cfg = for_seed(cfg, seed)
    model = pretrained_path(cfg)
    out = model.parent
    with file_lock(model):  # one pre-training per network at a time: the others wait for it
        if force:
            model.unlink(missing_ok=True)
            (out / "last.pt").unlink(missing_ok=True)
        # damaged files of the cache are made again, not reported: they are the cache's own
        _discard_if_corrupt(model, "cached pre-trained network", "pre-training it again")
        if not model.is_file():
            _discard_if_corrupt(out / "last.pt", "pre-training resume file",
                                "pre-training restarts from its first epoch")
            train(cfg, out, tracking_uri)
        else:
            log.info("using cached pre-trained network %s", model)
    return model


def _discard_if_corrupt(path: Path, what: str, then: str) -> None:
    """Delete ``path`` with a warning if it is not a readable checkpoint."""
    if not path.is_file():
        return
    try:
        load_checkpoint(path)
    except CorruptCheckpointError as e:
        log.warning("%s %s is damaged (%s): deleted, %s", what, path, e.found, then)
        path.unlink(missing_ok=True)


