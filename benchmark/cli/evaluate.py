"""Batched prediction and ``scenecl evaluate``: score predictions against a scene's labels.

``scenecl evaluate --pred DIR --scene SCENE`` scores uint8 NYU40 PNGs named like the frames
(``<n>.png``, at label resolution); ``--checkpoint CKPT`` runs a network instead (colour resized
to the checkpoint's training size, predicted ids upsampled back to label resolution, nearest).
torch is imported only where a network runs.

Scoring zero labelled pixels is an error naming what was scored, not an accuracy of 0. The
scene's tolerated data problems (label ids the tsv does not list, ...) are warned about once
and reported in the JSON output as ``data_issues``.
"""

from __future__ import annotations

import json
import logging
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from scenecl.benchmark.config import Config, load_config
from scenecl.benchmark.data.cache import resize_image
from scenecl.benchmark.data.frames import FrameStore
from scenecl.benchmark.data.predictions import read_prediction
from scenecl.benchmark.data.scannet import ScanNetScene
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.metrics.confusion import ConfusionMatrix
from scenecl.benchmark.models.checkpoint import model_from_checkpoint
from scenecl.benchmark.models.inference import inference_copy
from scenecl.benchmark.models.prediction import predict, score_model
from scenecl.benchmark.runtime.device import configure_threads, resolve_device
from scenecl.benchmark.runtime.progress import Progress
from scenecl.mapping.camera import resize_labels
from scenecl.mapping.nyu40 import NAMES

log = logging.getLogger(__name__)

def _labelled_scene(scene_dir: str | Path | ScanNetScene) -> ScanNetScene:
    scene = scene_dir if isinstance(scene_dir, ScanNetScene) else ScanNetScene(scene_dir)
    if not scene.has_labels:
        raise UserError(f"{scene.dir} has no label-filt/ folder: nothing to score against")
    return scene


def _pseudo_label_hint(pred_dir: Path) -> str:
    labels = pred_dir / "labels"
    if (pred_dir / "summary.json").is_file() and labels.is_dir():
        return f"; {pred_dir} is a `scenecl pseudo-label` output: pass --pred {labels}"
    return ""


def score_prediction_dir(pred_dir: str | Path, scene_dir: str | Path | ScanNetScene):
    """(confusion matrix, frames scored) of the PNGs in ``pred_dir`` against the scene."""
    scene = _labelled_scene(scene_dir)
    pred_dir = Path(pred_dir)
    if not pred_dir.is_dir():
        raise UserError(f"prediction folder {pred_dir} does not exist")
    frames = set(scene.frames)
    names = sorted((p.stem for p in pred_dir.glob("*.png")), key=lambda n: (len(n), n))
    if not names:
        raise UserError(f"{pred_dir} has no <frame>.png predictions{_pseudo_label_hint(pred_dir)}")
    unknown = [n for n in names if n not in frames]
    if unknown:
        raise UserError(f"{pred_dir}: {len(unknown)} PNG(s) name no frame of {scene.dir}, "
                        f"e.g. {unknown[:3]}; the folder must hold <frame>.png predictions only"
                        f"{_pseudo_label_hint(pred_dir)}")

    def pair(name: str):
        return read_prediction(pred_dir / f"{name}.png", scene.color_size), scene.label(name)

    cm = ConfusionMatrix()
    with ThreadPoolExecutor(2) as pool:
        for pred, gt in Progress(pool.map(pair, names), total=len(names), desc="scoring",
                                 leave=False):
            cm.update(pred, gt)
    return cm, len(names)


def score_checkpoint(ckpt_path: str | Path, scene_dir: str | Path | ScanNetScene, device="auto",
                     batch_size: int = 16) -> tuple[ConfusionMatrix, int]:
    """(confusion matrix, frames scored) of a checkpoint's network on every frame of the scene."""

    configure_threads()
    scene = _labelled_scene(scene_dir)
    dev = resolve_device(device)
    model, ckpt = model_from_checkpoint(ckpt_path, dev)
    net = inference_copy(model)
    size = tuple(ckpt["image_size"])

    def load(name: str):
        return resize_image(scene.color(name), size), scene.label(name)

    cm = ConfusionMatrix()
    names = scene.frames
    bar = Progress(total=len(names), desc="predicting", leave=False)
    with ThreadPoolExecutor(2) as pool, bar:
        for s in range(0, len(names), batch_size):
            loaded = list(pool.map(load, names[s : s + batch_size]))
            pred = predict(net, np.stack([im for im, _ in loaded]), batch_size, dev)
            for p, (_, gt) in zip(pred, loaded, strict=True):
                cm.update(resize_labels(p, gt.shape), gt)
            bar.update(len(loaded))
    return cm, len(names)


def format_table(scores: dict, title: str) -> str:
    lines = [title]
    lines.append(f"  accuracy {scores['accuracy']:.4f}   mIoU {scores['miou']:.4f}   "
                 f"mean class accuracy {scores['mean_class_accuracy']:.4f}")
    lines.append(f"  pixels {scores['pixels']}   coverage {scores['coverage']:.4f}")
    lines.append(f"  {'id':>3}  {'class':<16} {'IoU':>7} {'acc':>7}")
    for cid, iou in scores["per_class_iou"].items():
        acc = scores["per_class_accuracy"][cid]
        lines.append(f"  {cid:>3}  {NAMES[cid]:<16} {iou:7.4f} {acc:7.4f}")
    return "\n".join(lines)


def _nothing_labelled(scene: ScanNetScene, what: str, n: int) -> str:
    """Why ``n`` frames of ``scene`` have no labelled pixel, from what the reader counted."""
    issues = scene.issues
    why = []
    if issues.get("label_pixels_unmapped"):
        ids = sorted(scene.unmapped_ids)
        why.append(f"{issues['label_pixels_unmapped']} pixels have raw ids that "
                   f"{scene.labels_tsv} does not list (e.g. {ids[:5]}): add them to it")
    if issues.get("label_pixels_mapped_to_0"):
        why.append(f"{issues['label_pixels_mapped_to_0']} pixels have ids the tsv maps to "
                   "nyu40id 0")
    because = "; ".join(why) if why else "the label-filt images are all 0 (unlabeled)"
    return (f"{what}: nothing to score: the {n} frames' ground truth in {scene.dir / 'label-filt'} "
            f"has no labelled pixel ({because})")


def score_split(ckpt_path: str | Path, cfg: Config, scene: str,
                split: str) -> tuple[ConfusionMatrix, int]:
    """(confusion matrix, frames) of a checkpoint's network on a benchmark scene's ``adapt`` or
    ``test`` frames, at the config's training resolution: the frames and the scoring of a run."""
    if scene not in cfg.data.scenes:
        raise UserError(f"--scene {scene}: not a scene of the config (data.scenes: "
                        f"{', '.join(cfg.data.scenes)})")
    configure_threads()
    model, _ = model_from_checkpoint(ckpt_path, resolve_device(cfg.device))
    frames = getattr(FrameStore(cfg).scene(scene), split)
    return score_model(model, frames.images, frames.labels), len(frames)


def cli(args) -> int:
    if args.split:
        if not args.checkpoint:
            raise UserError("--split scores a network: give --checkpoint, not --pred")
        cfg = load_config(args.config, args.overrides)
        cm, n = score_split(args.checkpoint, cfg, args.scene, args.split)
        scores = cm.compute(ignore_undefined=args.ignore_undefined,
                            what=f"{args.checkpoint} on the {args.split} frames of {args.scene}")
        scores["frames"] = n
        _print(args, scores, f"{args.checkpoint} on the {args.split} frames of {args.scene} "
               f"({n} frames)")
        return 0
    scene = _labelled_scene(args.scene)
    if args.pred:
        cm, n = score_prediction_dir(args.pred, scene)
        source = args.pred
    else:
        device = "auto"
        if args.config or args.overrides:

            device = load_config(args.config, args.overrides).device
        cm, n = score_checkpoint(args.checkpoint, scene, device)
        source = args.checkpoint
    what = f"{source} on {scene.dir}"
    if not cm.labelled_pixels:  # the message has the counts: no warning before it
        raise UserError(_nothing_labelled(scene, what, n))
    issues = scene.warn_issues()
    scores = cm.compute(ignore_undefined=args.ignore_undefined, what=what)
    scores["frames"] = n
    scores["data_issues"] = issues
    _print(args, scores, f"{source} on {args.scene} ({n} frames)")
    return 0


def _print(args, scores: dict, title: str) -> None:
    print(json.dumps(scores, indent=1) if args.json else format_table(scores, title))
