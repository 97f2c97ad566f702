"""``scenecl pseudo-label``: fuse one scene's labels in 3D and render them back per frame.

    scenecl pseudo-label --scene data/synthetic/scans/scene0000_00 --labels gt --out OUT
    scenecl pseudo-label --scene DIR --labels pred:PRED_DIR --out OUT --fallback prediction
    scenecl evaluate --pred OUT/labels --scene DIR

``--labels gt`` fuses ``label-filt`` (mapped to NYU40): GT-Pse, the upper bound. ``pred:DIR``
fuses uint8 NYU40 PNGs ``DIR/<frame>.png`` of any resolution (read as the colour camera, its
intrinsics scaled to the PNG size). ``fallback: prediction`` fills undefined pixels from the
frame's own prediction (resampled to the colour resolution by nearest neighbour); with ``gt``
there is no prediction, so undefined pixels stay 0.

Output layout::

    OUT/labels/<frame>.png   every frame with a valid pose (also those whose depth was
                             unusable): uint8 NYU40 at the colour resolution, 0 = undefined.
                             Only frame PNGs: ``scenecl evaluate --pred OUT/labels`` scores them,
                             ``--labels pred:OUT/labels`` fuses them again
    OUT/mesh.ply             the map's mesh in NYU40 colours (a backend with a mesh:
                             :class:`~scenecl.mapping.backend.HasMesh`, as the built-in TSDF)
    OUT/confidence.ply       viridis: dark = uncertain, yellow = certain, grey = no evidence
    OUT/preview.png          three frames: image, ground truth, pseudo-label
    OUT/summary.json         frames fused, rendered and skipped (with reasons), timings, map
                             size, agreement with ground truth, the data problems counted

``labels/`` is written under a temporary name and appears complete; ``summary.json`` comes last.
An ``OUT`` that holds an earlier result is refused (frames of two runs would mix): pick a new or
empty folder, or delete the old result.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image
from pydantic import ValidationError

from scenecl.benchmark.config import MappingConfig, load_config
from scenecl.benchmark.data.predictions import read_prediction
from scenecl.benchmark.data.reader import RGBDSequence, open_reader
from scenecl.benchmark.errors import BadFrameError, ConfigError, UserError
from scenecl.benchmark.files import write_json_atomic
from scenecl.benchmark.pipeline.labelling import Observation, fuse
from scenecl.benchmark.report.figures import label_grid
from scenecl.benchmark.runtime.progress import Progress
from scenecl.mapping import apply_fallback, scale_intrinsics
from scenecl.mapping.backend import HasMesh, check_backend, class_evidence
from scenecl.mapping.evidence import mean_confidence

log = logging.getLogger(__name__)

LABELS = "labels"  # OUT/labels/<frame>.png
EXTRAS = ("summary.json", "mesh.ply", "confidence.ply", "preview.png")


@dataclass(frozen=True)
class LabelSource:
    """``gt`` (the scene's label-filt) or a folder of predicted PNGs."""

    pred_dir: Path | None = None

    @classmethod
    def parse(cls, spec: str) -> LabelSource:
        if spec == "gt":
            return cls()
        if spec.startswith("pred:") and spec[5:]:
            d = Path(spec[5:])
            if not d.is_dir():
                raise UserError(f"--labels {spec}: {d} is not a folder of <frame>.png predictions")
            if (d / LABELS).is_dir() and (d / "summary.json").is_file() \
                    and not any(p.stem.isdigit() for p in d.glob("*.png")):
                raise UserError(f"--labels {spec}: {d} is a `scenecl pseudo-label` output; its "
                                f"frame PNGs are in {d / LABELS}: pass pred:{d / LABELS}")
            return cls(d)
        raise UserError(f"--labels {spec!r}: use 'gt' or 'pred:DIR'")

    @property
    def is_gt(self) -> bool:
        return self.pred_dir is None

    def read(self, scene: RGBDSequence, name: str) -> np.ndarray:
        """NYU40 uint8 labels of one frame (ground truth at colour resolution, or the PNG)."""
        if self.pred_dir is None:  # ground truth
            return scene.label(name)
        path = self.pred_dir / f"{name}.png"
        if not path.is_file():
            raise BadFrameError(
                f"{path}: prediction is missing. Predict every frame, or set data.on_bad_frame=skip"
            )
        return read_prediction(path)  # any resolution: fused with scaled colour intrinsics


def mapping_section(cfg_mapping: MappingConfig, **flags) -> MappingConfig:
    """The config's mapping section with the CLI flags that were given laid over it."""
    given = {k: v for k, v in flags.items() if v is not None}
    try:
        return MappingConfig.model_validate({**cfg_mapping.model_dump(), **given})
    except ValidationError as e:
        errs = "; ".join(f"{'.'.join(map(str, x['loc']))}: {x['msg']}" for x in e.errors())
        raise ConfigError(f"invalid mapping option: {errs}") from None


def check_out_dir(out: Path) -> None:
    """Refuse an output folder that holds an earlier result (or is not a folder)."""
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} is a file; pick a folder for the output")
    if not out.is_dir():
        return
    found = [n for n in (LABELS, *EXTRAS) if (out / n).exists()]
    found += sorted(p.name for p in out.glob("*.png") if p.stem.isdigit())[:3]  # older layout
    if found:
        raise UserError(f"--out {out} holds an earlier result ({', '.join(found[:4])}); its frames "
                        "would mix with this run's: pick a new or empty folder, or delete the "
                        "old result")


def _nothing_fused(scene: RGBDSequence, skipped: dict[str, str], mapping: MappingConfig,
                   what: str) -> str:
    """Why no frame of ``scene`` could be fused, counted by reason."""
    reasons: dict[str, int] = {}
    for r in skipped.values():
        key = r if r in ("invalid pose", "no valid depth") else "unreadable"
        reasons[key] = reasons.get(key, 0) + 1
    parts = []
    if reasons.get("invalid pose"):
        parts.append(f"{reasons['invalid pose']} have an invalid (-inf) pose")
    if reasons.get("no valid depth"):
        eight = scene.issues_of(scene.frames).get("depth_8bit_frames", 0)
        parts.append(f"{reasons['no valid depth']} have no depth reading within "
                     f"[{mapping.depth_min}, {mapping.depth_max}] m (mapping.depth_min/max)"
                     + (f", {eight} of them 8-bit depth PNGs (ScanNet depth is uint16 "
                        "millimetres)" if eight else ""))
    if reasons.get("unreadable"):
        first = next(r for r in skipped.values() if r not in ("invalid pose", "no valid depth"))
        parts.append(f"{reasons['unreadable']} were skipped as unreadable (e.g. {first})")
    return f"{scene.id}: {what}: of its {len(scene.frames)} frames, " + "; ".join(parts)


def pseudo_label_scene(
    scene: RGBDSequence,
    source: LabelSource,
    out_dir: str | Path,
    mapping: MappingConfig,
    on_bad_frame: str = "error",
    progress: bool = True,
) -> dict:
    """Fuse, mesh and render one scene; writes the outputs (layout: module docstring) and
    returns the summary."""
    out = Path(out_dir)
    check_out_dir(out)
    out.mkdir(parents=True, exist_ok=True)
    K_depth, K_color = scene.intrinsic_depth, scene.intrinsic_color
    color_size = scene.color_size
    skipped: dict[str, str] = {}

    def bad(name: str, err: BadFrameError) -> None:
        if on_bad_frame != "skip":
            raise err
        log.warning("skipping frame %s: %s", name, err)
        skipped[name] = str(err)

    # Poses first: frames with an invalid pose are neither fused nor rendered.
    poses: dict[str, np.ndarray] = {}
    for name in scene.frames:
        try:
            pose = scene.pose(name)
        except BadFrameError as e:
            bad(name, e)
            continue
        if pose is None:
            skipped[name] = "invalid pose"
        else:
            poses[name] = pose

    if not poses:
        raise UserError(_nothing_fused(scene, skipped, mapping, "no frame has a valid pose, "
                                       "nothing to map"))
    predicted: set[str] = set()  # frames whose prediction could be read: the fallback

    def observations():
        for name, pose in poses.items():
            try:
                labels = source.read(scene, name)
                if not source.is_gt:
                    predicted.add(name)
                depth = scene.depth(name)
            except BadFrameError as e:
                bad(name, e)
                continue
            K_label = scale_intrinsics(K_color, color_size, labels.shape)
            yield Observation(name, depth, K_depth, pose, labels, K_label)

    fusion = fuse(observations(), mapping, desc=f"fusing {scene.name}", progress=progress,
                  total=len(poses))
    skipped.update({name: "no valid depth" for name in fusion.empty})
    if not fusion.fused:
        raise UserError(_nothing_fused(scene, skipped, mapping, "no frame could be fused"))
    labels_dir = out / f".{LABELS}.{os.getpid()}.tmp"  # appears as OUT/labels when complete
    shutil.rmtree(labels_dir, ignore_errors=True)
    labels_dir.mkdir()
    try:
        summary = _render(scene, source, out, labels_dir, poses, predicted, fusion, mapping,
                          skipped, progress)
        os.replace(labels_dir, out / LABELS)
    finally:
        shutil.rmtree(labels_dir, ignore_errors=True)
    write_json_atomic(out / "summary.json", summary)
    return summary


def _render(scene: RGBDSequence, source: LabelSource, out: Path, labels_dir: Path,
            poses: dict[str, np.ndarray], predicted: set[str], fusion, mapping: MappingConfig,
            skipped: dict[str, str], progress: bool) -> dict:
    """Finish (the TSDF: mesh) and render the fused map at every pose into ``labels_dir``; write
    the extras into ``out``; return the summary."""
    K_color, color_size = scene.intrinsic_color, scene.color_size
    mapper = fusion.mapper
    t0 = time.perf_counter()
    mapper.finish()
    mesh_s = time.perf_counter() - t0  # the TSDF meshes itself in finish()
    fallback = "ignore" if source.is_gt else mapping.fallback
    render_ms: list[float] = []
    defined: list[float] = []
    agreement = np.zeros(3, np.int64)  # labelled GT pixels, of them defined, of them correct
    names = list(poses)
    shown = {names[i] for i in np.linspace(0, len(names) - 1, min(3, len(names))).astype(int)}
    preview: list[tuple] = []  # (image, ground truth or None, pseudo-label) of the shown frames
    for name, pose in Progress(poses.items(), desc=f"rendering {scene.name}", disable=not progress):
        t0 = time.perf_counter()
        labels, _ = mapper.render(pose, K_color, color_size)
        render_ms.append((time.perf_counter() - t0) * 1e3)
        defined.append(float((labels > 0).mean()))
        if scene.has_labels:
            agreement += _agreement(scene, name, labels)
        if fallback == "prediction" and name in predicted:
            labels = apply_fallback(labels, source.read(scene, name), "prediction")
        Image.fromarray(labels).save(labels_dir / f"{name}.png")
        if name in shown:
            preview += _preview_frame(scene, name, labels)

    if preview:
        images, gts, pseudo = zip(*preview, strict=True)
        rows = {"ground truth": np.stack(gts)} if all(g is not None for g in gts) else {}
        rows["pseudo-label"] = np.stack(pseudo)
        what = "ground truth" if source.is_gt else "predictions"
        label_grid(np.stack(images), rows, out / "preview.png",
                   title=f"{scene.name}: {what} fused in 3D and rendered back")
    mesh = mapper.mesh() if isinstance(mapper, HasMesh) else None
    if mesh is not None:
        mesh.save(out / "mesh.ply", colors="labels")
        mesh.save(out / "confidence.ply", colors="confidence")
    counts, _ = class_evidence(mapper)
    return {
        "scene": scene.name,
        "labels": "gt" if source.is_gt else f"pred:{source.pred_dir}",
        "labels_dir": LABELS,
        "frames": len(scene.frames),
        "frames_integrated": len(fusion.fused),
        "frames_rendered": len(render_ms),
        "frames_skipped": sorted(skipped, key=int),
        "skip_reasons": {k: skipped[k] for k in sorted(skipped, key=int)},
        "integrate_ms_median": _median(fusion.integrate_ms),
        "render_ms_median": _median(render_ms),
        "mesh_seconds": round(mesh_s, 3),
        "render_size": list(color_size),
        "defined_fraction_mean": _mean(defined),
        "fallback": fallback,
        "map_bytes": mapper.memory_bytes(),
        "voxels": len(counts),
        "mean_confidence": mean_confidence(counts, mapping.measurement_prob),
        # Rendered labels (before fallback) against the scene's ground truth, where it has one.
        "gt_labelled_pixels": int(agreement[0]),
        "gt_defined_fraction": _ratio(agreement[1], agreement[0]),
        "gt_accuracy_defined": _ratio(agreement[2], agreement[1]),
        "mesh_vertices": None if mesh is None else len(mesh.vertices),
        "mesh_triangles": None if mesh is None else len(mesh),
        "mapping": mapping.model_dump(mode="json"),
        "data_issues": _data_issues(scene),
    }


def _data_issues(scene: RGBDSequence) -> dict[str, int]:
    """The counts of tolerated data problems in the frames read (the ScanNet reader's keys:
    :data:`scenecl.benchmark.data.scannet.ISSUE_KEYS`), warned about."""
    counts = scene.issues_of(scene.frames)
    line = scene.describe_issues(counts)
    if line:
        log.warning("%s", line)
    return counts


def _preview_frame(scene: RGBDSequence, name: str, labels: np.ndarray) -> list[tuple]:
    try:
        return [(scene.color(name), scene.label(name) if scene.has_labels else None, labels)]
    except BadFrameError:
        return []


def _agreement(scene: RGBDSequence, name: str, labels: np.ndarray) -> np.ndarray:
    try:
        gt = scene.label(name)
    except BadFrameError:
        return np.zeros(3, np.int64)
    lab = gt > 0
    hit = lab & (labels > 0)
    return np.array([lab.sum(), hit.sum(), (hit & (labels == gt)).sum()], np.int64)


def _ratio(a: int, b: int) -> float | None:
    return round(float(a) / float(b), 5) if b else None


def _median(xs: list[float]) -> float | None:
    return round(float(np.median(xs)), 3) if xs else None


def _mean(xs: list[float]) -> float | None:
    return round(float(np.mean(xs)), 4) if xs else None


def cli(args) -> int:
    cfg = load_config(args.config, args.overrides)
    mapping = mapping_section(
        cfg.mapping,
        voxel_size=args.voxel_size,
        fallback=args.fallback,
        min_confidence=args.min_confidence,
    )
    check_backend(mapping.backend)
    scene = open_reader(cfg).sequence(args.scene)
    source = LabelSource.parse(args.labels)
    if source.is_gt and not scene.has_labels:
        raise UserError(f"--labels gt: {scene.id} has no ground-truth labels (label-filt/)")
    s = pseudo_label_scene(scene, source, args.out, mapping, on_bad_frame=cfg.data.on_bad_frame)
    lines = [
        f"{s['scene']}: fused {s['frames_integrated']} frames, skipped "
        f"{len(s['frames_skipped'])}; median integrate {s['integrate_ms_median']} ms, "
        f"render {s['render_ms_median']} ms per frame",
        f"map {s['map_bytes'] / 2**20:.1f} MiB, {s['voxels']} labelled voxels, "
        f"{s['defined_fraction_mean']:.1%} of pixels defined on average",
    ]
    if s["gt_accuracy_defined"] is not None:
        lines.append(
            f"against ground truth: {s['gt_defined_fraction']:.1%} of labelled pixels defined, "
            f"{s['gt_accuracy_defined']:.1%} of those correct"
        )
    out = Path(args.out)
    written = [n for n in ("mesh.ply", "confidence.ply", "preview.png") if (out / n).is_file()]
    files = ", ".join(written) + " and summary.json" if written else "summary.json"
    lines.append(
        f"wrote {s['frames_rendered']} pseudo-label PNGs to {out / LABELS} (score them with "
        f"`scenecl evaluate --pred {out / LABELS} --scene {scene.id}`); {files} to {out}"
    )
    print("\n".join(lines))
    return 0
