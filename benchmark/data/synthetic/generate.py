"""``scenecl generate``: the synthetic benchmark, written in ScanNet's export layout.

Python API::

    generate_dataset(cfg: SyntheticConfig, out, workers=None, progress=True) -> dict
        The whole data set under ``out``: adaptation scenes ``scene0000_00`` ...
        (``cfg.adaptation_scenes`` rooms, up to ``cfg.sequences_per_scene`` trajectories each),
        the pre-training pool ``scene0010_00``, ``scene0011_00``, ... (one sequence per room),
        ``scannetv2-labels.combined.tsv``, ``preview.png`` and ``summary.json``. Finished
        sequences are skipped, so an interrupted run resumes. Returns the summary.

    generate_scene(out_root, name, cfg, kind=None, depth_size=None, frames=None, noise=None,
                   progress=False, nthreads=0) -> dict
        One sequence ``name`` (e.g. ``"scene0000_01"``: room 0, trajectory 1) under
        ``out_root/scans/``, e.g. at another depth resolution for the mapping benchmark. ``kind``
        is ``"adaptation"`` or ``"pretrain"`` (default: by scene number). The room depends only
        on ``cfg.seed`` and the scene number, the trajectory also on the sequence number.
        Writes the label tsv if missing. Returns the sequence's statistics.

Randomness: every sequence draws from ``np.random.default_rng([seed, scene, stream, seq])``
streams (room layout, style, trajectory, sensor, invalid poses, clutter, pose error, label
filtering), so output is byte-identical for a seed whatever the order or number of worker
processes. The realism factors (``synthetic.pose_error``, ``synthetic.label_filt``) draw from
streams of their own and only when on: while off, the output is what it was before they existed,
and so are the sequences' fingerprints (they list a factor only when it is on).
"""

from __future__ import annotations

import json
import logging
import os
import re
import shutil
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from scenecl.benchmark.config import SyntheticConfig
from scenecl.benchmark.data.generated import read_stats
from scenecl.benchmark.data.scannet import LABELS_TSV
from scenecl.benchmark.data.synthetic.camera import intrinsics, trajectory
from scenecl.benchmark.data.synthetic.categories import RAW_ID, nyu40_lookup, write_label_tsv
from scenecl.benchmark.data.synthetic.label_filt import (
    LabelFilt,
    filtered_labels,
    unannotated_objects,
)
from scenecl.benchmark.data.synthetic.pose_error import PoseError, recorded_poses
from scenecl.benchmark.data.synthetic.preview import write_preview
from scenecl.benchmark.data.synthetic.render import ViewGrid, build_scene, render
from scenecl.benchmark.data.synthetic.rooms import build_room
from scenecl.benchmark.data.synthetic.sensor import ColorCamera, blur_flow, depth_measurement
from scenecl.benchmark.data.synthetic.shift import CLUTTER_ITEMS, Shift
from scenecl.benchmark.data.synthetic.styles import assign_materials, sample_lighting
from scenecl.benchmark.data.synthetic.writer import SequenceWriter
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.runtime.progress import Progress
from scenecl.mapping.nyu40 import NAMES, NUM_CLASSES

log = logging.getLogger(__name__)

GENERATOR_VERSION = 4  # bump when output changes for the same settings (old output is redone)
FIRST_PRETRAIN_SCENE = 10
KINDS = ("adaptation", "pretrain")
_NAME = re.compile(r"^scene(\d{4})_(\d{2})$")


def _name_numbers(name: str) -> tuple[int, int]:
    """(scene, sequence) of a sequence name that :func:`_job_for` checked."""
    m = _NAME.match(name)
    assert m is not None, name
    return int(m.group(1)), int(m.group(2))


# random streams of a sequence
_LAYOUT, _STYLE, _TRAJECTORY, _SENSOR, _INVALID, _CLUTTER, _POSE_ERROR, _LABEL_FILT = range(8)
# the realism factors: in a sequence's fingerprint only when on
_REALISM = ("pose_error", "label_filt")


@dataclass(frozen=True)
class SequenceJob:
    """Everything that determines one sequence's files."""

    name: str
    kind: str
    seed: int
    shift: Shift
    revisit: float
    frames: int
    depth_size: tuple[int, int]
    color_scale: int
    noise: float
    invalid_pose_fraction: float
    max_depth: float
    version: int = GENERATOR_VERSION
    pose_error: PoseError = PoseError()
    label_filt: LabelFilt = LabelFilt()

    @property
    def scene_number(self) -> int:
        return _name_numbers(self.name)[0]

    @property
    def sequence(self) -> int:
        return _name_numbers(self.name)[1]

    def rng(self, stream: int, per_sequence: bool = True) -> np.random.Generator:
        key = [self.seed, self.scene_number, stream] + ([self.sequence] if per_sequence else [])
        return np.random.default_rng(key)

    def fingerprint(self) -> dict:
        d = asdict(self)  # the shift as a dict of its factors
        d["depth_size"] = list(d["depth_size"])
        for k in _REALISM:
            if not getattr(self, k).on:
                del d[k]
        return d


def target_shift(cfg: SyntheticConfig) -> Shift:
    """The adaptation scenes' shift factors (the pre-training rooms have none)."""
    return Shift(**cfg.shift.model_dump())


def target_pose_error(cfg: SyntheticConfig) -> PoseError:
    """The adaptation scenes' pose error (the pre-training rooms' poses stay exact: pre-training
    never reads them)."""
    return PoseError(**cfg.pose_error.model_dump())


def label_filt(cfg: SyntheticConfig) -> LabelFilt:
    """Every scene's unlabelled pixels (ScanNet's 2D labels are all of this kind)."""
    return LabelFilt(**cfg.label_filt.model_dump())


def first_pretrain_scene(cfg: SyntheticConfig) -> int:
    return max(FIRST_PRETRAIN_SCENE, cfg.adaptation_scenes)


def sequences_of_scene(cfg: SyntheticConfig, index: int) -> int:
    """As in ScanNet, scenes have different numbers of sequences: every third has one fewer."""
    n = cfg.sequences_per_scene
    return n - 1 if n > 1 and index % 3 == 1 else n


def adaptation_scene_ids(cfg: SyntheticConfig) -> list[str]:
    """The generated adaptation scenes (they carry the shift), ``scene0000`` on."""
    return [f"scene{i:04d}" for i in range(cfg.adaptation_scenes)]


def plan(cfg: SyntheticConfig) -> list[SequenceJob]:
    """All sequences of the data set: adaptation scenes first, then the pre-training pool."""
    common: dict[str, Any] = dict(
        seed=cfg.seed, depth_size=tuple(cfg.depth_size), color_scale=cfg.color_scale,
        noise=cfg.noise, invalid_pose_fraction=cfg.invalid_pose_fraction,
        max_depth=cfg.max_depth, label_filt=label_filt(cfg))
    jobs = []
    for i, scene in enumerate(adaptation_scene_ids(cfg)):
        for s in range(sequences_of_scene(cfg, i)):
            jobs.append(SequenceJob(f"{scene}_{s:02d}", "adaptation", shift=target_shift(cfg),
                                    revisit=cfg.revisit, frames=cfg.frames_per_sequence,
                                    pose_error=target_pose_error(cfg), **common))
    first = first_pretrain_scene(cfg)
    for i in range(first, first + cfg.pretrain_rooms):
        jobs.append(SequenceJob(f"scene{i:04d}_00", "pretrain", shift=Shift(), revisit=0.0,
                                frames=cfg.pretrain_frames_per_room, **common))
    return jobs


def _invalid_frames(job: SequenceJob) -> set[int]:
    """A short run of frames with lost tracking (ScanNet writes their poses as -inf)."""
    f, n = job.invalid_pose_fraction, job.frames
    k = int(round(f * n))
    if f > 0 and n >= 10:
        k = max(k, 1)
    if k == 0:
        return set()
    start = int(job.rng(_INVALID).integers(1, max(2, n - k)))
    return set(range(start, min(n, start + k)))


def _render_sequence(job: SequenceJob, root: Path, nthreads: int, on_frame=None) -> dict:
    """Render and write one sequence; returns its statistics (also stored in the folder).

    ``nthreads`` is for Open3D's ray casting (0 = all cores); numpy's BLAS is kept to one
    thread, its threads only add overhead to the many small 3×N products here.
    """
    with threadpool_limits(1):
        return _write_sequence(job, root, nthreads, on_frame)


def _write_sequence(job: SequenceJob, root: Path, nthreads: int, on_frame) -> dict:

    shift = job.shift
    room = build_room(job.rng(_LAYOUT, per_sequence=False),
                      clutter=int(round(shift.clutter * CLUTTER_ITEMS)),
                      clutter_rng=job.rng(_CLUTTER, per_sequence=False))
    style = job.rng(_STYLE, per_sequence=False)
    materials, part_materials = assign_materials(room, style, shift)
    scene = build_scene(room, materials, part_materials,
                        sample_lighting(style, shift.illumination), style, nthreads)
    poses = trajectory(room, job.frames, job.rng(_TRAJECTORY), shift.viewpoint, job.revisit)
    recorded = (recorded_poses(poses, job.pose_error, job.rng(_POSE_ERROR))
                if job.pose_error.on else poses)
    invalid = _invalid_frames(job)

    k_depth, k_color = intrinsics(job.depth_size, job.color_scale)
    grid = ViewGrid(k_depth, k_color, job.depth_size, job.color_scale)
    sensor_rng = job.rng(_SENSOR)
    camera = ColorCamera(sensor_rng, job.noise, grid.color_size, shift.sensor)
    writer = SequenceWriter(root, job.name)
    writer.write_intrinsics(k_color, k_depth)
    filt = job.label_filt
    radius = filt.band_radius(grid.color_size[1])
    left_out = (unannotated_objects(len(room.objects), filt.unannotated, job.rng(_LABEL_FILT))
                if filt.unannotated > 0 else np.zeros(0, np.int64))
    pixels = np.zeros(NUM_CLASSES + 1, np.int64)
    lut = nyu40_lookup()
    for i, pose in enumerate(poses):
        view = render(scene, grid, pose, nthreads)
        neighbour = poses[i - 1] if i > 0 else poses[min(1, len(poses) - 1)]
        flow = blur_flow(view.depth_points, pose, neighbour, camera.blur_amount(), k_color, grid)
        color = camera.capture(view, flow)
        depth = depth_measurement(view, sensor_rng, job.noise, job.max_depth, job.depth_size[1])
        label = filtered_labels(view.label, view.instance, radius, left_out)
        writer.write_frame(i, color, depth, None if i in invalid else recorded[i], label)
        pixels += np.bincount(lut[label.ravel()], minlength=NUM_CLASSES + 1)
        if on_frame:
            on_frame()
    writer.write_meta(k_color, k_depth, grid.color_size, job.depth_size, job.frames,
                      room.scene_type)
    stats = {
        "generator": job.fingerprint(),
        "scene_type": room.scene_type,
        "room_size": [round(float(v), 3) for v in room.size],
        "frames": job.frames,
        "invalid_frames": sorted(invalid),
        "nyu40_pixels": pixels.tolist(),
        "raw_instances": {str(RAW_ID[c]): n for c, n in sorted(room.category_counts().items())},
    }
    writer.write_stats(stats)
    writer.commit()
    return stats


def _existing_stats(job: SequenceJob, root: Path) -> dict | None:
    """Stats of a finished sequence with the same settings; None if it is not there yet."""

    final = root / "scans" / job.name
    if not final.exists():
        return None
    stats = read_stats(final)
    want = job.fingerprint()
    have = (stats or {}).get("generator") or {}
    if have != want and have.get("version", 0) < want["version"]:
        # our own output from an older generator version (whose settings may be named
        # differently): the same settings give other output now, so replace it
        log.info("%s: regenerating (generator version %s -> %s)", final, have.get("version"),
                 want["version"])
        shutil.rmtree(final)
        return None
    if have != want:
        raise UserError(
            f"{final} exists but was not generated with these settings "
            f"({job.fingerprint()}). Delete it (or all of {root}) or choose another --out"
        )
    return stats


def _job_for(name: str, cfg: SyntheticConfig, kind, depth_size, frames, noise) -> SequenceJob:
    m = _NAME.match(name)
    if not m:
        raise UserError(f"scene name {name!r} must look like scene0000_00")
    number = int(m.group(1))
    if kind is None:
        kind = "adaptation" if number < first_pretrain_scene(cfg) else "pretrain"
    if kind not in KINDS:
        raise UserError(f"kind {kind!r} must be one of {KINDS}")
    adaptation = kind == "adaptation"
    h, w = depth_size or cfg.depth_size
    return SequenceJob(
        name=name, kind=kind, seed=cfg.seed, shift=target_shift(cfg) if adaptation else Shift(),
        revisit=cfg.revisit if adaptation else 0.0,
        frames=frames or (cfg.frames_per_sequence if adaptation else cfg.pretrain_frames_per_room),
        depth_size=(h, w), color_scale=cfg.color_scale,
        noise=cfg.noise if noise is None else noise,
        invalid_pose_fraction=cfg.invalid_pose_fraction, max_depth=cfg.max_depth,
        pose_error=target_pose_error(cfg) if adaptation else PoseError(),
        label_filt=label_filt(cfg))


def generate_scene(out_root, name: str, cfg: SyntheticConfig, kind: str | None = None,
                   depth_size: tuple[int, int] | None = None, frames: int | None = None,
                   noise: float | None = None, progress: bool = False, nthreads: int = 0) -> dict:
    """Generate one sequence (see the module docstring); skipped if already there."""
    root = Path(out_root)
    job = _job_for(name, cfg, kind, depth_size, frames, noise)
    stats = _existing_stats(job, root)
    if stats is None:
        with Progress(total=job.frames, desc=name, unit="frame", disable=not progress) as bar:
            stats = _render_sequence(job, root, nthreads, on_frame=lambda: bar.update())
    if not (root / LABELS_TSV).exists():
        write_label_tsv(root / LABELS_TSV, {int(k): v for k, v in stats["raw_instances"].items()})
    return stats


def _auto_workers(jobs: list[SequenceJob]) -> int:
    """One process per core for big jobs; in-process when starting workers (a few seconds of
    imports each) would cost more than it saves (about 1 µs of work per depth pixel)."""
    work_s = sum(j.frames * j.depth_size[0] * j.depth_size[1] for j in jobs) * 1e-6
    return (os.cpu_count() or 1) if work_s > 20 else 1


def _worker(job: SequenceJob, root: str) -> dict:
    return _render_sequence(job, Path(root), nthreads=1)


def _frequencies(pixels: np.ndarray) -> dict[str, float]:
    total = max(int(pixels[1:].sum()), 1)
    return {NAMES[c]: round(float(pixels[c]) / total, 5) for c in range(1, NUM_CLASSES + 1)
            if pixels[c] > 0}


def _disk_usage(root: Path) -> int:
    total = 0
    for dirpath, _, files in os.walk(root / "scans"):
        total += sum(os.path.getsize(os.path.join(dirpath, f)) for f in files)
    return total


def generate_dataset(cfg: SyntheticConfig, out, workers: int | None = None,
                     progress: bool = True) -> dict:
    """Generate (or complete) the whole data set under ``out``; returns the summary."""
    root = Path(out)
    root.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    jobs = plan(cfg)
    done = {j.name: s for j in jobs if (s := _existing_stats(j, root)) is not None}
    todo = [j for j in jobs if j.name not in done]
    if (root / ".partial").exists():
        shutil.rmtree(root / ".partial")
    workers = max(1, min(workers or cfg.workers or _auto_workers(todo), len(todo)))
    with Progress(total=sum(j.frames for j in todo), desc="generate", unit="frame",
              disable=not progress or not todo) as bar:
        if workers == 1:
            for j in todo:
                done[j.name] = _render_sequence(j, root, nthreads=0, on_frame=lambda: bar.update())
        else:
            ctx = get_context("spawn")  # Open3D/Embree threads do not survive fork
            pool = ProcessPoolExecutor(workers, mp_context=ctx)
            try:
                futures = {pool.submit(_worker, j, str(root)): j for j in todo}
                for fut in as_completed(futures):
                    j = futures[fut]
                    done[j.name] = fut.result()
                    bar.update(j.frames)
            finally:  # on an error or Ctrl-C, do not start the remaining sequences
                pool.shutdown(wait=True, cancel_futures=True)
    if (root / ".partial").exists():
        shutil.rmtree(root / ".partial", ignore_errors=True)

    # label tsv: instance counts per raw category, each room counted once
    counts: dict[int, int] = {}
    seen_rooms = set()
    for j in jobs:
        if j.scene_number in seen_rooms:
            continue
        seen_rooms.add(j.scene_number)
        for raw, n in done[j.name]["raw_instances"].items():
            counts[int(raw)] = counts.get(int(raw), 0) + n
    write_label_tsv(root / LABELS_TSV, counts)

    split_pixels = {k: np.zeros(NUM_CLASSES + 1, np.int64) for k in KINDS}
    for j in jobs:
        split_pixels[j.kind] += np.asarray(done[j.name]["nyu40_pixels"])
    pixels = split_pixels["adaptation"] + split_pixels["pretrain"]
    summary = {
        "out": str(root),
        "seconds": round(time.perf_counter() - start, 1),
        "generated_sequences": len(todo),
        "skipped_sequences": len(jobs) - len(todo),
        "sequences": len(jobs),
        "frames": sum(j.frames for j in jobs),
        "invalid_pose_frames": sum(len(done[j.name]["invalid_frames"]) for j in jobs),
        "bytes": _disk_usage(root),
        "classes_present": int((pixels[1:] > 0).sum()),
        "class_pixel_frequency": _frequencies(pixels),
        "class_pixel_frequency_by_split": {k: _frequencies(v) for k, v in split_pixels.items()},
        "config": cfg.model_dump(mode="json"),
    }
    if todo or not (root / "preview.png").exists() or not (root / "summary.json").exists():

        write_preview(root, [j.name for j in jobs if j.kind == "pretrain"],
                      [j.name for j in jobs if j.kind == "adaptation"], target_shift(cfg))
        (root / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def format_summary(s: dict) -> str:
    lines = [
        f"wrote {s['out']}: {s['sequences']} sequences ({s['generated_sequences']} new, "
        f"{s['skipped_sequences']} already there), {s['frames']} frames "
        f"({s['invalid_pose_frames']} with invalid pose) in {s['seconds']:.1f} s",
        f"size on disk: {s['bytes'] / 2**20:.1f} MiB",
        f"NYU40 classes present: {s['classes_present']}; pixel frequencies:",
    ]
    freq = sorted(s["class_pixel_frequency"].items(), key=lambda kv: -kv[1])
    lines += [f"  {name:<16} {100 * f:6.2f} %" for name, f in freq]
    lines.append(f"preview: {Path(s['out']) / 'preview.png'}; summary: "
                 f"{Path(s['out']) / 'summary.json'}")
    return "\n".join(lines)


