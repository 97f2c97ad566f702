"""Frames decoded once, resized to the training resolution and kept as arrays on disk.

Epochs then read memory-mapped uint8 arrays instead of re-decoding JPEGs. The cache key is a hash
of the frame list, each file's size and modification time, and the resolution, so edited or
re-exported frames are decoded again.

Tolerated data problems of the decoded frames (label ids the tsv does not list, 8-bit depth,
extension case, skipped bad frames: :data:`scenecl.benchmark.data.scannet.ISSUE_KEYS`) are
counted per sequence in :attr:`FrameArrays.issues`, kept beside the arrays (``issues.json``) and
warned about once per sequence and process, also when the frames come from the cache.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import shutil
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

from scenecl.benchmark.data.reader import SceneReader
from scenecl.benchmark.data.scannet import add_issues, describe_issues
from scenecl.benchmark.data.splits import FrameRef
from scenecl.benchmark.errors import BadFrameError
from scenecl.benchmark.files import file_lock, reported_full, temp_path
from scenecl.benchmark.home import key_path
from scenecl.benchmark.runtime.progress import Progress
from scenecl.mapping.camera import resize_labels

log = logging.getLogger(__name__)

CACHE_VERSION = "2"  # 2: depth in the key, issues.json
MAX_WARNING_LINES = 5  # sequences warned about one by one; more are summed up in one line
_warned: set[str] = set()  # warnings already given in this process


@dataclass
class FrameArrays:
    """Frames at training resolution. ``labels`` are NYU40 ids (0 where a scene has none).

    ``issues``: per sequence (``scene0000_00``) with any, the counts of tolerated data problems
    (keys: :data:`scenecl.benchmark.data.scannet.ISSUE_KEYS`), e.g.
    ``{"scene0000_00": {"label_frames_unmapped": 3, "label_pixels_unmapped": 5120}}``;
    :attr:`issue_counts` sums them over sequences."""

    images: np.ndarray  # (N, H, W, 3) uint8
    labels: np.ndarray  # (N, H, W) uint8
    poses: np.ndarray  # (N, 4, 4) float64 camera-to-world
    refs: list[FrameRef]
    issues: dict[str, dict[str, int]] = field(default_factory=dict)
    key: str = ""  # the frame cache's key (its folder); "" for frames not read from it

    def __len__(self) -> int:
        return len(self.refs)

    @property
    def issue_counts(self) -> dict[str, int]:
        total: dict[str, int] = {}
        for counts in self.issues.values():
            add_issues(total, counts)
        return total


def merge_issues(*arrays: FrameArrays) -> dict[str, dict[str, int]]:
    """The :attr:`FrameArrays.issues` of several frame sets (a scene's adapt and test splits)
    summed per sequence, e.g. for a job's record."""
    out: dict[str, dict[str, int]] = {}
    for a in arrays:
        for seq, counts in a.issues.items():
            add_issues(out.setdefault(seq, {}), counts)
    return out


def fingerprint(reader: SceneReader, refs: list[FrameRef], size: tuple[int, ...]) -> str:
    """Hash of the frames' files (path, size, modification time of each of
    :meth:`RGBDSequence.files <scenecl.benchmark.data.reader.RGBDSequence.files>`: colour,
    depth, labels and pose) at ``size``: regenerated or edited data gets another key. Paths
    inside the project home count relative to it (:func:`~scenecl.benchmark.home.key_path`)."""
    h = hashlib.sha256(json.dumps([CACHE_VERSION, *size]).encode())
    for r in refs:
        h.update(f"{key_path(r.scene_dir)}/{r.name}".encode())
        for p in reader.sequence(r.scene_dir).files(r.name):
            try:
                st = p.stat()
                h.update(f"{st.st_size}:{st.st_mtime_ns}".encode())
            except FileNotFoundError:
                h.update(b"missing")
    return h.hexdigest()[:16]


def resize_image(img: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    h, w = size
    if img.shape[:2] == (h, w):
        return img
    return np.asarray(Image.fromarray(img).resize((w, h), Image.Resampling.BILINEAR))


def _decode(reader: SceneReader, ref: FrameRef, size: tuple[int, int]):
    scene = reader.sequence(ref.scene_dir)
    pose = scene.pose(ref.name)
    if pose is None:
        raise BadFrameError(f"{scene.id}: the pose of frame {ref.name} is invalid")
    image = resize_image(scene.color(ref.name), size)
    scene.check_depth(ref.name)  # read later by the mapping: missing or 8-bit depth shows now
    if scene.has_labels:
        labels = resize_labels(scene.label(ref.name), size)
    else:
        labels = np.zeros(size, np.uint8)
    return image, labels, pose


def load_frames(
    reader: SceneReader,
    refs: list[FrameRef],
    size: tuple[int, int],
    cache_dir: str | Path,
    on_bad_frame: str = "error",
    desc: str = "decoding frames",
) -> FrameArrays:
    """Decode ``refs`` (frames of ``reader``'s sequences) at ``size`` (h, w), or read them from
    the cache. Bad frames raise
    :class:`BadFrameError` naming the file, or are skipped (and logged) with
    ``on_bad_frame=skip``."""
    h, w = size
    size = (h, w)  # also from a list
    folder = Path(cache_dir) / "frames" / fingerprint(reader, refs, size)
    if (folder / "refs.json").is_file():
        return _cached_frames(folder)
    with file_lock(folder):  # jobs in parallel (the Ray executor) decode each entry once
        if (folder / "refs.json").is_file():
            return _cached_frames(folder)
        return _decode_all(reader, refs, size, folder, on_bad_frame, desc)


def _cached_frames(folder: Path) -> FrameArrays:
    kept = [FrameRef(*r) for r in json.loads((folder / "refs.json").read_text())]
    report = _read_issues(folder)
    _warn(report["warnings"])
    return FrameArrays(
        images=np.load(folder / "images.npy", mmap_mode="r"),
        labels=np.load(folder / "labels.npy", mmap_mode="r"),
        poses=np.load(folder / "poses.npy"),
        refs=kept,
        issues=report["issues"],
        key=folder.name,
    )


def _decode_all(reader: SceneReader, refs: list[FrameRef], size: tuple[int, int], folder: Path,
                on_bad_frame: str, desc: str) -> FrameArrays:
    images = np.empty((len(refs), *size, 3), np.uint8)
    labels = np.empty((len(refs), *size), np.uint8)
    poses = np.empty((len(refs), 4, 4), np.float64)
    ok = np.ones(len(refs), bool)

    def work(i: int):
        try:
            images[i], labels[i], poses[i] = _decode(reader, refs[i], size)
        except BadFrameError as e:
            if on_bad_frame != "skip":
                raise
            log.warning("skipping frame: %s", e)
            ok[i] = False

    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        for _ in Progress(pool.map(work, range(len(refs))), total=len(refs), desc=desc,
                          leave=False):
            pass
    kept = [r for r, k in zip(refs, ok, strict=True) if k]
    issues, warnings = _issues(reader, refs, ok, desc)
    _warn(warnings)
    arrays = FrameArrays(images[ok], labels[ok], poses[ok], kept, issues, key=folder.name)

    # A whole folder appears at once (atomic_path replaces single files only).
    tmp = temp_path(folder)
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        with reported_full(folder):  # checked while the temp folder still takes the space
            tmp.mkdir(parents=True)
            np.save(tmp / "images.npy", arrays.images)
            np.save(tmp / "labels.npy", arrays.labels)
            np.save(tmp / "poses.npy", arrays.poses)
            (tmp / "issues.json").write_text(json.dumps({"issues": issues,
                                                         "warnings": warnings}))
            (tmp / "refs.json").write_text(json.dumps([[r.scene_dir, r.name] for r in kept]))
            with contextlib.suppress(OSError):  # another process finished the same cache first
                os.replace(tmp, folder)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return arrays


def _issues(reader: SceneReader, refs: list[FrameRef], ok: np.ndarray, desc: str):
    """(issue counts per sequence, warning lines) of the frames ``refs``; ``ok`` marks the ones
    that were decoded (the others were skipped)."""
    by_seq: dict[str, list[int]] = {}
    for i, r in enumerate(refs):
        by_seq.setdefault(r.scene_dir, []).append(i)
    issues: dict[str, dict[str, int]] = {}
    lines: list[str] = []
    for seq_dir, idx in by_seq.items():
        scene = reader.sequence(seq_dir)
        counts = scene.issues_of(refs[i].name for i in idx if ok[i])
        add_issues(counts, {"frames_skipped": int((~ok[idx]).sum())})
        if counts:
            issues[scene.name] = counts
            line = scene.describe_issues(counts, frames=len(idx))
            if line:
                lines.append(f"{desc}: {line}")
    if len(lines) > MAX_WARNING_LINES:
        total: dict[str, int] = {}
        for counts in issues.values():
            add_issues(total, counts)
        summary = describe_issues(f"{desc}: {len(lines)} sequences", total, frames=len(refs))
        lines = [f"{summary} (per sequence: issues.json in the frame cache)"]
    return issues, lines


def _read_issues(folder: Path) -> dict:
    try:
        report = json.loads((folder / "issues.json").read_text())
        return {"issues": dict(report["issues"]), "warnings": list(report["warnings"])}
    except (OSError, ValueError, KeyError, TypeError):
        return {"issues": {}, "warnings": []}


def _warn(lines: list[str]) -> None:
    for line in lines:
        if line not in _warned:
            _warned.add(line)
            log.warning("%s", line)
