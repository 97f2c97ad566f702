"""``scenecl pretrain``: the pre-trained networks of a config, each trained if not cached
(:mod:`scenecl.benchmark.pipeline.pretraining`), with their source and target scores."""

from __future__ import annotations

import time
from pathlib import Path

from scenecl.benchmark.config import Config, load_config
from scenecl.benchmark.data.cache import load_frames
from scenecl.benchmark.data.reader import open_reader
from scenecl.benchmark.data.splits import adaptation_split
from scenecl.benchmark.home import project_path
from scenecl.benchmark.models.checkpoint import load_checkpoint, model_from_checkpoint
from scenecl.benchmark.models.inference import inference_copy
from scenecl.benchmark.models.prediction import score_model
from scenecl.benchmark.models.pretrained import network_seeds
from scenecl.benchmark.pipeline.pretraining import EVAL_BATCH, ensure_pretrained
from scenecl.benchmark.runtime.device import resolve_device
from scenecl.benchmark.tracking.tracker import tracking_uri


def _gap_rows(cfg: Config, path: Path, device) -> list[tuple[str, dict]]:
    """Scores on the adaptation scenes' test frames (the domain gap)."""

    model, _ = model_from_checkpoint(path, device)
    net = inference_copy(model)
    rows = []
    reader = open_reader(cfg)
    for scene in cfg.data.scenes:
        _, test_refs = adaptation_split(cfg, scene)
        frames = load_frames(reader, test_refs, cfg.data.image_size,
                             project_path(cfg.data.cache_dir), cfg.data.on_bad_frame,
                             desc=f"{scene} test frames")
        rows.append((scene, score_model(net, frames.images, frames.labels, EVAL_BATCH,
                                        device).compute()))
    return rows


def cli(args) -> int:
    cfg = load_config(args.config, args.overrides)
    for seed in network_seeds(cfg):
        t0 = time.perf_counter()
        path = ensure_pretrained(cfg, force=args.force, seed=seed,
                                 tracking_uri=tracking_uri(cfg))
        ckpt = load_checkpoint(path)
        print(f"pre-trained network of seed {seed}: {path} ({time.perf_counter() - t0:.0f} s)")
        src = (ckpt.get("metrics") or {}).get("source_test")
        if src:
            print(f"  pre-training pool test: accuracy {src['accuracy']:.4f}  "
                  f"mIoU {src['miou']:.4f}")
        for scene, s in _gap_rows(cfg, path, resolve_device(cfg.device)):
            print(f"  {scene} test frames:    accuracy {s['accuracy']:.4f}  mIoU {s['miou']:.4f}")
    return 0
