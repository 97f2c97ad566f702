"""One reader for ScanNet's export layout, used for real ScanNet and the synthetic benchmark.

Layout (see DESIGN.md)::

    <root>/scannetv2-labels.combined.tsv
    <root>/scans/<scene>/color/<n>.jpg           colour, own resolution + intrinsics
    <root>/scans/<scene>/depth/<n>.png           uint16 millimetres, 0 = missing
    <root>/scans/<scene>/pose/<n>.txt            4x4 camera-to-world, all -inf = invalid
    <root>/scans/<scene>/intrinsic/intrinsic_{color,depth}.txt
    <root>/scans/<scene>/label-filt/<n>.png      uint16 raw ScanNet ids at colour resolution
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
from PIL import Image

from scenecl.benchmark.errors import BadFrameError, UserError
from scenecl.mapping.nyu40 import NUM_CLASSES

log = logging.getLogger(__name__)

LABELS_TSV = "scannetv2-labels.combined.tsv"


def read_label_map(tsv: str | Path) -> np.ndarray:
    """Lookup table raw ScanNet id → NYU40 id (uint8) from the ``id`` and ``nyu40id`` columns."""
    tsv = Path(tsv)
    try:
        with tsv.open(newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
    except OSError as e:
        raise UserError(f"cannot read label map {tsv}: {e.strerror}") from None
    if not rows or "id" not in rows[0] or "nyu40id" not in rows[0]:
        raise UserError(f"label map {tsv} needs tab-separated columns 'id' and 'nyu40id'")
    pairs = [(int(r["id"]), int(r["nyu40id"] or 0)) for r in rows]
    lut = np.zeros(max(i for i, _ in pairs) + 1, dtype=np.uint8)
    for raw, nyu in pairs:
        lut[raw] = nyu if 0 <= nyu <= NUM_CLASSES else 0
    return lut


def read_matrix(path: Path) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as e:
        raise BadFrameError(f"{path}: cannot read a 4x4 matrix ({e})") from None
    if m.shape != (4, 4):
        raise BadFrameError(f"{path}: expected a 4x4 matrix, got shape {m.shape}")
    return m


def _image_size(path: Path) -> tuple[int, int]:
    try:
        with Image.open(path) as im:
            return im.height, im.width
    except OSError as e:
        raise BadFrameError(f"{path}: cannot open image ({e})") from None


def _load_image(path: Path, what: str) -> np.ndarray:
    if not path.is_file():
        raise BadFrameError(f"{path}: {what} is missing. Restore it, or set data.on_bad_frame=skip")
    try:
        with Image.open(path) as im:
            im.load()
            return np.asarray(im)
    except OSError as e:
        raise BadFrameError(
            f"{path}: {what} is corrupt ({e}). Re-export it, or set data.on_bad_frame=skip"
        ) from None


@dataclass
class Frame:
    """One decoded frame. ``label`` is NYU40 (uint8) at colour resolution, or None."""

    scene: str
    name: str
    color: np.ndarray  # HxWx3 uint8
    depth: np.ndarray  # hxw float32 metres, 0 = missing
    pose: np.ndarray  # 4x4 float64 camera-to-world (finite)
    label: np.ndarray | None


class ScanNetScene:
    """A ScanNet-layout sequence folder ``<root>/scans/<scene>``."""

    def __init__(
        self,
        scene_dir: str | Path,
        label_map: np.ndarray | None = None,
        labels_tsv: str | Path | None = None,
    ):
        self.dir = Path(scene_dir)
        self.name = self.dir.name
        if not (self.dir / "color").is_dir():
            raise UserError(
                f"{self.dir} is not a ScanNet scene folder (no color/ inside); "
                "expected <root>/scans/<scene>/{color,depth,pose,intrinsic}"
            )
        self._label_map = label_map
        self._labels_tsv = Path(labels_tsv) if labels_tsv else self.dir.parent.parent / LABELS_TSV

    # -- metadata -------------------------------------------------------------------------
    @cached_property
    def frames(self) -> list[str]:
        """All frame names, sorted numerically (names are unpadded integers)."""
        names = [p.stem for p in (self.dir / "color").glob("*.jpg")]
        bad = [n for n in names if not n.isdigit()]
        if bad:
            raise UserError(f"{self.dir / 'color'}: frame names must be integers, got {bad[:3]}")
        return sorted(names, key=int)

    @cached_property
    def intrinsic_color(self) -> np.ndarray:
        return read_matrix(self.dir / "intrinsic" / "intrinsic_color.txt")[:3, :3].copy()

    @cached_property
    def intrinsic_depth(self) -> np.ndarray:
        return read_matrix(self.dir / "intrinsic" / "intrinsic_depth.txt")[:3, :3].copy()

    @cached_property
    def color_size(self) -> tuple[int, int]:
        return _image_size(self.path("color", self.frames[0]))

    @cached_property
    def depth_size(self) -> tuple[int, int]:
        return _image_size(self.path("depth", self.frames[0]))

    @cached_property
    def has_labels(self) -> bool:
        return (self.dir / "label-filt").is_dir()

    @cached_property
    def label_map(self) -> np.ndarray:
        if self._label_map is None:
            self._label_map = read_label_map(self._labels_tsv)
        return self._label_map

    def path(self, kind: str, name: str) -> Path:
        ext = {"color": ".jpg", "pose": ".txt"}.get(kind, ".png")
        return self.dir / kind / f"{name}{ext}"

    # -- per-frame reads ------------------------------------------------------------------
    def pose(self, name: str) -> np.ndarray | None:
        """Camera-to-world 4x4, or None where ScanNet marks the pose invalid (non-finite)."""
        path = self.path("pose", name)
        if not path.is_file():
            raise BadFrameError(
                f"{path}: pose is missing. Restore it, or set data.on_bad_frame=skip"
            )
        m = read_matrix(path)
        return m if np.isfinite(m).all() else None

    @cached_property
    def poses(self) -> dict[str, np.ndarray | None]:
        return {n: self.pose(n) for n in self.frames}

    def valid_frames(self) -> list[str]:
        """Frames with a finite pose; invalid ones are counted and logged."""
        valid = [n for n, p in self.poses.items() if p is not None]
        skipped = len(self.frames) - len(valid)
        if skipped:
            log.info("%s: skipping %d frame(s) with invalid pose", self.name, skipped)
        return valid

    def color(self, name: str) -> np.ndarray:
        im = _load_image(self.path("color", name), "colour image")
        if im.ndim != 3 or im.shape[2] != 3:
            raise BadFrameError(f"{self.path('color', name)}: expected RGB, got shape {im.shape}")
        return im

    def depth(self, name: str) -> np.ndarray:
        path = self.path("depth", name)
        d = _load_image(path, "depth image")
        if d.ndim != 2 or d.shape != self.depth_size:
            raise BadFrameError(f"{path}: expected {self.depth_size} depth, got {d.shape}")
        return d.astype(np.float32) / 1000.0

    def label(self, name: str) -> np.ndarray:
        """NYU40 ids (uint8) at colour resolution; raw ids unknown to the tsv map to 0."""
        path = self.path("label-filt", name)
        raw = _load_image(path, "label image")
        if raw.shape != self.color_size:
            raise BadFrameError(f"{path}: expected {self.color_size} labels, got {raw.shape}")
        lut = self.label_map
        return np.where(raw < len(lut), lut[np.minimum(raw, len(lut) - 1)], 0).astype(np.uint8)

    def load(self, name: str, labels: bool = True) -> Frame:
        pose = self.pose(name)
        if pose is None:
            raise BadFrameError(f"{self.path('pose', name)}: pose is invalid (-inf)")
        return Frame(
            scene=self.name,
            name=name,
            color=self.color(name),
            depth=self.depth(name),
            pose=pose,
            label=self.label(name) if labels and self.has_labels else None,
        )


def scene_sequences(root: str | Path, scene: str) -> list[ScanNetScene]:
    """All sequences ``<scene>_NN`` of a scene id such as ``scene0000``, sorted."""
    scans = Path(root) / "scans"
    dirs = sorted(p for p in scans.glob(f"{scene}_[0-9][0-9]") if p.is_dir())
    if not dirs:
        raise UserError(
            f"no sequences {scene}_NN under {scans}. "
            "Generate data with `scenecl generate` or set data.root to your ScanNet export"
        )
    lut = read_label_map(Path(root) / LABELS_TSV)
    return [ScanNetScene(d, label_map=lut) for d in dirs]


def list_scenes(root: str | Path) -> list[str]:
    """Scene ids (``sceneXXXX``) present under ``<root>/scans``."""
    scans = Path(root) / "scans"
    if not scans.is_dir():
        raise UserError(
            f"{scans} does not exist. Run `scenecl generate --config ... --out {root}` "
            "or point data.root at a ScanNet export"
        )
    return sorted({p.name.rsplit("_", 1)[0] for p in scans.iterdir() if p.is_dir()})
