"""``scenecl bench train``: training and inference throughput of the segmentation network.

Training, same model, batches and metric work, measured side by side (interleaved repeats):

- ``avalanche``: ``avalanche.training.Naive`` on an experience of the benchmark's
  ``AvalancheDataset`` with the segmentation plugin metrics (no loggers);
- ``plain``: a PyTorch loop over a ``DataLoader`` of the same dataset, updating the same metrics;
- ``plain_interpolate``: the same loop with the network's bilinear resizes done by
  ``F.interpolate`` instead of :mod:`scenecl.benchmark.models.resize` (what the matmul backward
  gains).

The bounds of the real loops (:mod:`~scenecl.benchmark.bench.train_pipeline`): ``bare_step``,
the network's own step on a fixed batch, against ``pipeline``, pre-training's and adaptation's
own code on cached frames, timed per stage, each pipeline back to back with its bare step;
JSON keys ``bare_step_img_s``,
``pipeline_pretrain_img_s``, ``pipeline_adapt_img_s``, ``pipeline_pretrain_ratio``,
``pipeline_adapt_ratio``.

Throughput counts steady-state iterations (after warm-up); each figure is the best of interleaved
repeats (background load only ever slows a run down; all runs are kept in the JSON).

Inference: :func:`predict` at the config's resolution and at 240×320 (padded to 256×320), next to
the variants it improves on (NCHW, ``no_grad``, unfolded batch norm; one thread) so that the gain
of each setting is visible.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import statistics
import time
import warnings
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from scenecl.benchmark.bench.train_pipeline import ADAPT_STRATEGIES, TrainLoops, seeded_model
from scenecl.benchmark.config import load_config
from scenecl.benchmark.data.datasets import (
    IGNORE_INDEX,
    SegmentationDataset,
    predicted_nyu40,
    to_image_tensor,
)
from scenecl.benchmark.metrics.plugin import ConfusionMetric, segmentation_metrics
from scenecl.benchmark.models import fast_scnn
from scenecl.benchmark.models.inference import inference_copy
from scenecl.benchmark.models.prediction import predict
from scenecl.benchmark.pipeline.experience import scene_experience
from scenecl.benchmark.runtime import allocator
from scenecl.benchmark.runtime.device import configure_threads, resolve_device
from scenecl.mapping.nyu40 import NUM_CLASSES

log = logging.getLogger(__name__)

WARMUP = 3  # iterations excluded from timing (oneDNN primitive creation, allocator growth)
ITERATIONS = 16
REPEATS = 5
INFER_SIZES: list[tuple[int, int] | None] = [None, (240, 320)]  # None: the config's data.image_size


def random_frames(n: int, size: tuple[int, int], seed: int = 0):
    """Blocky random labels with images that depend on them (a learnable, realistic load)."""
    rng = np.random.default_rng(seed)
    h, w = size
    labels = rng.integers(0, NUM_CLASSES + 1, (n, h // 16 + 1, w // 16 + 1), dtype=np.uint8)
    labels = labels.repeat(16, 1).repeat(16, 2)[:, :h, :w]
    images = (labels[..., None] * np.array([37, 91, 151])) % 256 + rng.integers(0, 32, (n, h, w, 3))
    return images.astype(np.uint8), np.ascontiguousarray(labels)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _throughput(stamps: list[float], batch: int) -> float:
    steady = stamps[WARMUP:]
    return (len(steady) - 1) * batch / (steady[-1] - steady[0])


def time_plain(cfg, images, labels, batch, device) -> float:

    model = seeded_model(cfg, device)
    opt = torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9)
    metrics = [ConfusionMetric("accuracy"), ConfusionMetric("miou")]
    loader = DataLoader(SegmentationDataset(images, labels), batch_size=batch, shuffle=True,
                        drop_last=True, pin_memory=device.type == "cuda")
    stamps = []
    model.train()
    for x, y in loader:
        x, y = x.to(device, non_blocking=True), y.to(device, non_blocking=True)
        out = model(x)
        loss = F.cross_entropy(out, y, ignore_index=IGNORE_INDEX)
        opt.zero_grad()
        loss.backward()
        opt.step()
        for m in metrics:
            m.update(out, y)
        _sync(device)
        stamps.append(time.perf_counter())
    return _throughput(stamps, batch)


@contextmanager
def interpolate_resizes():
    """Fast-SCNN with ``F.interpolate`` for every bilinear resize (the reference kernel)."""

    def interpolate(x, size):
        return F.interpolate(x, size=tuple(size), mode="bilinear", align_corners=False)

    saved = fast_scnn.resize_bilinear, fast_scnn.upsample_logits
    fast_scnn.resize_bilinear = fast_scnn.upsample_logits = interpolate
    try:
        yield
    finally:
        fast_scnn.resize_bilinear, fast_scnn.upsample_logits = saved


def time_plain_interpolate(cfg, images, labels, batch, device) -> float:
    with interpolate_resizes():
        return time_plain(cfg, images, labels, batch, device)


def time_avalanche(cfg, images, labels, batch, device) -> float:
    from avalanche.core import SupervisedPlugin
    from avalanche.training import Naive
    from avalanche.training.plugins import EvaluationPlugin


    class Stamps(SupervisedPlugin):
        def __init__(self):
            super().__init__()
            self.t: list[float] = []

        def after_training_iteration(self, strategy, **kwargs):
            _sync(device)
            self.t.append(time.perf_counter())

    model = seeded_model(cfg, device)
    stamps = Stamps()
    with warnings.catch_warnings():  # "no loggers": intended, metrics are computed, not logged
        warnings.simplefilter("ignore", UserWarning)
        evaluator = EvaluationPlugin(*segmentation_metrics(epoch=True), loggers=[])
    strategy = Naive(
        model=model, optimizer=torch.optim.SGD(model.parameters(), lr=1e-3, momentum=0.9),
        criterion=torch.nn.CrossEntropyLoss(ignore_index=IGNORE_INDEX), train_mb_size=batch,
        train_epochs=1, evaluator=evaluator, plugins=[stamps], device=device,
    )
    strategy.train(scene_experience(images, labels, "bench"), drop_last=True)
    return _throughput(stamps.t, batch)


def time_inference(model, images, batch, device, variant: str) -> float:
    """Images/s of ``predict`` (variant ``predict``) or of a simpler loop missing some of its
    settings (``nchw+no_grad+bn``: plain eval mode; ``+inference_mode``; ``+channels_last``)."""
    if variant == "predict":
        net = inference_copy(model)
        predict(net, images[:batch], batch, device)  # warm-up
        _sync(device)
        t = time.perf_counter()
        predict(net, images, batch, device)
        _sync(device)
        return len(images) / (time.perf_counter() - t)
    nhwc = variant == "+channels_last"
    net = model.eval()
    net.channels_last = nhwc  # honoured by Fast-SCNN's forward
    net.to(memory_format=torch.channels_last if nhwc else torch.contiguous_format)
    ctx = torch.no_grad if variant.startswith("nchw") else torch.inference_mode
    h, w = images.shape[1:3]
    pad = (0, -w % 32, 0, -h % 32)
    try:
        with ctx():
            stamps = []
            for s in range(0, len(images), batch):
                x = to_image_tensor(torch.from_numpy(images[s : s + batch])).to(device)
                x = F.pad(x, pad, mode="replicate") if any(pad) else x
                if not nhwc:
                    x = x.contiguous()
                predicted_nyu40(net(x)[..., :h, :w]).cpu()
                _sync(device)
                stamps.append(time.perf_counter())
        return _throughput(stamps, batch)
    finally:
        model.channels_last = True
        model.to(memory_format=torch.channels_last)


# The bare step each pipeline is measured against: the same optimizer, batch and replayed share.
BARE_OF = {"pretrain": "bare_step_pretrain", "finetune": "bare_step",
           "replay": "bare_step_replay", "urma": "bare_step"}


def bound_ratios(best: dict[str, dict], runs: dict[str, list[float]]) -> dict:
    """Each pipeline against the bare step it was paired with; the adaptation figure is the
    worse of fine-tuning and replay (URMA's extra heads are its own cost: it is reported, not
    targeted). A ratio is the median over repeats of the pipeline's images/s over its bare
    step's, the two timed back to back (``runs["bare_for_<loop>"]``): the machine's speed
    drifts within minutes (2x seen on a shared VM), and the bests of two loops can fall into
    different repeats. ``best``: the best run of each pipeline and of each kind of bare step."""
    rows = {}
    for loop in BARE_OF:
        paired = [p / b for p, b in
                  zip(runs[f"pipeline_{loop}"], runs[f"bare_for_{loop}"], strict=True)]
        rows[loop] = {**best[f"pipeline_{loop}"], "bare_img_s": max(runs[f"bare_for_{loop}"]),
                      "ratio": round(statistics.median(paired), 4),
                      "ratios": [round(r, 4) for r in paired]}
    adapt = min(("finetune", "replay"), key=lambda k: rows[k]["ratio"])
    return {
        "bare_step_img_s": best["bare_step"]["img_s"],
        "bare_step_replay_img_s": best["bare_step_replay"]["img_s"],
        "bare_step_pretrain_img_s": best["bare_step_pretrain"]["img_s"],
        "pipeline_pretrain_img_s": rows["pretrain"]["img_s"],
        "pipeline_pretrain_ratio": rows["pretrain"]["ratio"],
        "pipeline_adapt_img_s": rows[adapt]["img_s"],
        "pipeline_adapt_ratio": rows[adapt]["ratio"],
        "pipeline_adapt_worst": adapt,
        "pipeline": rows,
    }


def timed_pairs(bounds: TrainLoops, repeat: int, runs: dict, best: dict) -> None:
    """One repeat of every pipeline next to its bare step, the bare step first in even
    repeats and second in odd ones (a drift within the pair then cancels over repeats)."""
    bare: dict[str, Callable[[], float | dict]] = {
        "bare_step": bounds.bare_adapt,
        "bare_step_replay": functools.partial(bounds.bare_adapt, bounds.replayed()),
        "bare_step_pretrain": bounds.bare_pretrain}
    pipelines: dict[str, Callable[[], float | dict]] = {
        "pretrain": bounds.pipeline_pretrain,
        **{s: functools.partial(bounds.pipeline_adapt, s) for s in ADAPT_STRATEGIES}}
    for loop, pipeline in pipelines.items():
        pair = [(f"bare_for_{loop}", BARE_OF[loop], bare[BARE_OF[loop]]),
                (f"pipeline_{loop}", f"pipeline_{loop}", pipeline)]
        for name, kind, fn in pair if repeat % 2 == 0 else pair[::-1]:
            out = fn()
            out = out if isinstance(out, dict) else {"img_s": round(out, 2)}
            runs.setdefault(name, []).append(out["img_s"])
            if out["img_s"] >= best.get(kind, {}).get("img_s", 0.0):
                best[kind] = out
            print(f"  train repeat {repeat + 1}: {name:18s} {out['img_s']:7.1f} img/s", flush=True)


def run(args) -> int:
    cfg = load_config(getattr(args, "config", None), getattr(args, "overrides", None))
    threads = configure_threads()
    device = resolve_device(cfg.device)
    size = cfg.data.image_size
    batch = cfg.adapt.batch_size
    n = batch * (ITERATIONS + WARMUP)
    images, labels = random_frames(n, size)
    print(f"bench train: {cfg.model.name}, {size[0]}x{size[1]}, batch {batch}, device {device}, "
          f"{threads} threads, {ITERATIONS} timed iterations x {REPEATS} repeats", flush=True)

    t0 = time.perf_counter()
    import avalanche  # noqa: F401  (import time is reported, not timed as training)

    results: dict = {"config": cfg.name, "device": str(device), "threads": threads,
                     "image_size": list(size), "batch_size": batch,
                     "avalanche_import_s": round(time.perf_counter() - t0, 2)}
    loops = {"plain": time_plain, "avalanche": time_avalanche,
             "plain_interpolate": time_plain_interpolate}
    runs: dict[str, list[float]] = {name: [] for name in loops}
    bounds = TrainLoops(cfg, device, WARMUP, ITERATIONS)
    best: dict[str, dict] = {}
    for r in range(REPEATS):  # interleaved, so that background load hits all alike
        for name, fn in loops.items():
            runs[name].append(fn(cfg, images, labels, batch, device))
            print(f"  train repeat {r + 1}: {name:18s} {runs[name][-1]:7.1f} img/s", flush=True)
        timed_pairs(bounds, r, runs, best)
    results |= bound_ratios(best, runs)
    plain, aval, interp = (max(runs[k]) for k in loops)
    results["train"] = {
        "plain_img_s": round(plain, 2), "avalanche_img_s": round(aval, 2),
        "avalanche_overhead": round(plain / aval - 1, 4),
        "plain_interpolate_img_s": round(interp, 2),
        "matmul_resize_speedup": round(plain / interp, 4),
        "runs": runs,
    }
    results["load_average_1min"] = round(os.getloadavg()[0], 2)
    results["malloc"] = allocator.in_effect()

    model = seeded_model(cfg, device)
    variants = ["nchw+no_grad+bn", "+inference_mode", "+channels_last", "predict"]
    if device.type == "cpu" and threads > 1:
        variants.append("predict_1_thread")
    results["inference"] = {}
    for s in INFER_SIZES:
        s = s or size
        imgs, _ = random_frames(16 * (WARMUP + 6), s, seed=1)
        row: dict[str, list[float]] = {v: [] for v in variants}
        for _ in range(REPEATS):  # interleaved variants
            for v in variants:
                torch.set_num_threads(1 if v.endswith("1_thread") else threads)
                row[v].append(time_inference(model, imgs, 16, device, v.split("_1_")[0]))
        torch.set_num_threads(threads)
        results["inference"][f"{s[0]}x{s[1]}"] = {v: round(max(r), 2) for v, r in row.items()}
        results["inference"][f"{s[0]}x{s[1]}_runs"] = row

    t = results["train"]
    print(f"\nthe training loops against the network's bare step (best of {REPEATS}):")
    for name, p in results["pipeline"].items():
        stages = "  ".join(f"{k} {v:.1f}" for k, v in p["stages_ms"].items() if v >= 0.05)
        print(f"  {name:9s} {p['img_s']:7.1f} img/s, bare {p['bare_img_s']:.1f}: ratio "
              f"{p['ratio']:.2f} (median of the repeats' pairs)   ms/step: {stages}")
    print(f"\ntraining at {size[0]}x{size[1]}, batch {batch} (best of {REPEATS}):")
    print(f"  plain PyTorch loop   {t['plain_img_s']:7.1f} img/s")
    print(f"  Avalanche Naive      {t['avalanche_img_s']:7.1f} img/s   "
          f"overhead {100 * t['avalanche_overhead']:+.1f}%")
    print(f"  plain, F.interpolate {t['plain_interpolate_img_s']:7.1f} img/s   "
          f"matmul resizes: {t['matmul_resize_speedup']:.2f}x")
    print(f"inference, batch 16 (img/s, best of {REPEATS}):")
    for res, row in results["inference"].items():
        if not res.endswith("_runs"):
            print(f"  {res:>8s}  " + "  ".join(f"{k} {v:.1f}" for k, v in row.items()))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(results, indent=1))
        print(f"figures written to {args.json}")
    return 0
