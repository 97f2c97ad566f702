"""One reader for ScanNet's export layout, used for real ScanNet and the synthetic benchmark.

Layout (see DESIGN.md)::

    <root>/scannetv2-labels.combined.tsv
    <root>/scans/<scene>/color/<n>.jpg           colour, own resolution + intrinsics
    <root>/scans/<scene>/depth/<n>.png           uint16 millimetres, 0 = missing
    <root>/scans/<scene>/pose/<n>.txt            4x4 camera-to-world, all -inf = invalid
    <root>/scans/<scene>/intrinsic/intrinsic_{color,depth}.txt
    <root>/scans/<scene>/label-filt/<n>.png      uint16 raw ScanNet ids at colour resolution

Bad input is a :class:`UserError` naming the file (a label tsv cell: its line and column; an
empty ``color/``: the folder); a bad frame file a :class:`BadFrameError`. Tolerated problems are
read anyway and counted (:data:`ISSUE_KEYS`): raw ids the tsv does not list (read as 0),
extensions in another case (``3.JPG``), 8-bit depth PNGs.
"""

from __future__ import annotations

import csv
import logging
import os
import threading
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from functools import cached_property, lru_cache
from pathlib import Path
from typing import cast

import numpy as np
from PIL import Image

from scenecl.benchmark.data.generated import read_stats
from scenecl.benchmark.data.reader import RGBDSequence, SceneReader
from scenecl.benchmark.errors import BadFrameError, UserError
from scenecl.benchmark.home import project_path
from scenecl.mapping.nyu40 import NUM_CLASSES

log = logging.getLogger(__name__)

LABELS_TSV = "scannetv2-labels.combined.tsv"
EXTENSIONS = {"color": ".jpg", "depth": ".png", "pose": ".txt", "label-filt": ".png"}
MAX_RAW_ID = 65535  # label-filt PNGs are uint16

# Data problems the reader tolerates, counted per scene (:attr:`ScanNetScene.issues`) and per
# set of decoded frames (:attr:`scenecl.benchmark.data.cache.FrameArrays.issues`).
ISSUE_KEYS = {
    "label_frames_unmapped": "label images with raw ids the tsv does not list",
    "label_pixels_unmapped": "label pixels of those ids, read as 0 (unlabeled)",
    "label_pixels_mapped_to_0": "label pixels whose tsv row has nyu40id 0 or empty (unlabeled)",
    "files_unexpected_extension": "frame files whose extension differs in case, e.g. 3.JPG",
    "depth_8bit_frames": "8-bit depth PNGs (ScanNet depth is uint16 millimetres)",
    "frames_skipped": "unreadable frames skipped (data.on_bad_frame=skip)",
}
# what alone makes a warning; ``label_pixels_mapped_to_0`` is the tsv's own choice (ScanNet's and
# the synthetic tsv leave some categories unlabeled): reported in a warning, never its cause
WARN_KEYS = ("label_frames_unmapped", "files_unexpected_extension", "depth_8bit_frames",
             "frames_skipped")


_said: set[tuple] = set()  # the data notes this process logged
_said_lock = threading.Lock()


def _first_time(note: tuple) -> bool:
    """Whether ``note`` (a sequence's folder and what is said of it) is new to this process."""
    with _said_lock:
        new = note not in _said
        _said.add(note)
    return new


def add_issues(total: dict[str, int], more: dict[str, int]) -> dict[str, int]:
    for k, v in more.items():
        if v:
            total[k] = total.get(k, 0) + int(v)
    return total


def describe_issues(where: str, counts: dict[str, int], frames: int | None = None,
                    unmapped_ids: Iterable[int] = (), examples: Iterable[str] = (),
                    tsv: str = LABELS_TSV) -> str | None:
    """One line about the tolerated data problems of ``where`` (None if there is nothing to
    warn about)."""
    if not any(counts.get(k) for k in WARN_KEYS):
        return None
    of = f" of {frames}" if frames is not None else ""
    parts = []
    if counts.get("label_frames_unmapped"):
        ids = sorted(unmapped_ids)
        eg = f" (ids {', '.join(map(str, ids[:5]))}{', ...' if len(ids) > 5 else ''})" \
            if ids else ""
        parts.append(
            f"{counts['label_frames_unmapped']}{of} label images have raw ids that {tsv} does "
            f"not list{eg}: {counts.get('label_pixels_unmapped', 0)} pixels read as 0 "
            "(unlabeled); add those ids to the tsv")
    if counts.get("label_pixels_mapped_to_0"):
        parts.append(f"{counts['label_pixels_mapped_to_0']} label pixels are unlabeled by the "
                     "tsv itself (nyu40id 0 or empty)")
    if counts.get("files_unexpected_extension"):
        eg = list(examples)[:2]
        parts.append(f"{counts['files_unexpected_extension']} frame files have an unexpected "
                     f"extension case{' (' + ', '.join(eg) + ')' if eg else ''}, read anyway")
    if counts.get("depth_8bit_frames"):
        parts.append(f"{counts['depth_8bit_frames']}{of} depth PNGs are 8-bit (ScanNet depth is "
                     "uint16 millimetres: re-export them)")
    if counts.get("frames_skipped"):
        parts.append(f"{counts['frames_skipped']}{of} frames skipped as unreadable "
                     "(data.on_bad_frame=skip)")
    return f"{where}: " + "; ".join(parts)


def _cell(row: list[str], i: int) -> str:
    return row[i].strip() if i < len(row) else ""


def _int_cell(tsv: Path, line: int, column: str, value: str, hi: int, what: str) -> int:
    ok = value.isdigit() and int(value) <= hi  # isdigit: no sign, no decimals
    if not ok:
        shown = repr(value) if value else "an empty cell"
        raise UserError(f"{tsv} line {line}, column {column!r}: {shown} is not {what}; "
                        "fix or delete that row")
    return int(value)


@dataclass(frozen=True)
class LabelTable:
    """Raw ScanNet id → NYU40 id (``lut``, uint8) and which raw ids the tsv lists (``known``)."""

    lut: np.ndarray
    known: np.ndarray

    @classmethod
    def of(cls, lut: np.ndarray) -> LabelTable:
        """From a bare lookup table: every id it covers counts as listed."""
        return cls(np.asarray(lut, np.uint8), np.ones(len(lut), bool))

    def apply(self, raw: np.ndarray) -> tuple[np.ndarray, dict[str, int], list[int]]:
        """(NYU40 ids, issue counts, raw ids > 0 the tsv does not list) of a raw label image."""
        flat = raw.reshape(-1)
        if flat.dtype not in (np.uint8, np.uint16):
            flat = flat.astype(np.int64)
            flat = np.where((flat < 0) | (flat > MAX_RAW_ID), MAX_RAW_ID + 1, flat)
        hist = np.bincount(flat, minlength=len(self.lut))
        lut = np.zeros(len(hist), np.uint8)
        lut[: len(self.lut)] = self.lut
        listed = np.zeros(len(hist), bool)
        listed[: len(self.known)] = self.known
        listed[0] = True  # raw 0: not annotated in ScanNet, unlabeled by definition
        unmapped = np.flatnonzero((hist > 0) & ~listed)
        zeroed = (hist > 0) & listed & (lut == 0)
        zeroed[0] = False
        counts = {
            "label_frames_unmapped": int(len(unmapped) > 0),
            "label_pixels_unmapped": int(hist[unmapped].sum()),
            "label_pixels_mapped_to_0": int(hist[zeroed].sum()),
        }
        return lut[flat].reshape(raw.shape), counts, [int(i) for i in unmapped]


def read_label_table(tsv: str | Path) -> LabelTable:
    """The ``id`` → ``nyu40id`` columns of ScanNet's label tsv. A bad cell is a
    :class:`UserError` naming its line and column; an empty ``nyu40id`` means unlabeled (0)."""
    tsv = Path(tsv)
    try:
        with tsv.open(newline="", encoding="utf-8-sig") as f:
            reader = csv.reader(f, delimiter="\t")
            header = [c.strip() for c in next(reader, [])]
            if "id" not in header or "nyu40id" not in header:
                raise UserError(f"label map {tsv} needs tab-separated columns 'id' and "
                                f"'nyu40id' in its first line; found {header[:6]}")
            i_id, i_nyu = header.index("id"), header.index("nyu40id")
            pairs: dict[int, tuple[int, int]] = {}  # raw id -> (nyu40 id, line)
            for row in reader:
                if not any(c.strip() for c in row):
                    continue
                line = reader.line_num
                raw = _int_cell(tsv, line, "id", _cell(row, i_id), MAX_RAW_ID,
                                f"a raw ScanNet id (an integer in 0..{MAX_RAW_ID})")
                nyu_cell = _cell(row, i_nyu)
                nyu = _int_cell(tsv, line, "nyu40id", nyu_cell, NUM_CLASSES,
                                f"an NYU40 id (0..{NUM_CLASSES}, or empty for unlabeled)") \
                    if nyu_cell else 0
                if raw in pairs and pairs[raw][0] != nyu:
                    raise UserError(f"{tsv} line {line}, column 'id': id {raw} is listed again "
                                    f"(first on line {pairs[raw][1]}) with another nyu40id; "
                                    "keep one row")
                pairs.setdefault(raw, (nyu, line))
    except OSError as e:
        raise UserError(f"cannot read label map {tsv}: {e.strerror or e}") from None
    except (UnicodeDecodeError, csv.Error) as e:
        raise UserError(f"label map {tsv} is not a tab-separated text file ({e})") from None
    if not pairs:
        raise UserError(f"label map {tsv} has no rows below its header")
    n = max(pairs) + 1
    lut, known = np.zeros(n, np.uint8), np.zeros(n, bool)
    for raw, (nyu, _) in pairs.items():
        lut[raw], known[raw] = nyu, True
    return LabelTable(lut, known)


def read_label_map(tsv: str | Path) -> np.ndarray:
    """Lookup table raw ScanNet id → NYU40 id (uint8) from the ``id`` and ``nyu40id`` columns."""
    return read_label_table(tsv).lut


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
    """A ScanNet-layout sequence folder ``<root>/scans/<scene>``.

    Tolerated data problems (see :data:`ISSUE_KEYS`) are counted per frame file as files are
    read: :attr:`issues` sums them, :meth:`issues_of` for some frames, :meth:`warn_issues` logs
    them once. Frame files are found whatever the case of their extension (``3.JPG``), and
    counted when it is not the expected one."""

    def __init__(
        self,
        scene_dir: str | Path,
        label_map: np.ndarray | LabelTable | None = None,
        labels_tsv: str | Path | None = None,
    ):
        self.dir = Path(scene_dir)
        self.name = self.dir.name
        if not (self.dir / "color").is_dir():
            raise UserError(
                f"{self.dir / 'color'} does not exist: {self.dir} is not a ScanNet scene folder "
                "(no color/ inside); expected <root>/scans/<scene>/{color,depth,pose,intrinsic}"
            )
        if label_map is not None and not isinstance(label_map, LabelTable):
            label_map = LabelTable.of(label_map)
        self._label_table = label_map
        self._labels_tsv = Path(labels_tsv) if labels_tsv else self.dir.parent.parent / LABELS_TSV
        self._lock = threading.Lock()
        self._listings: dict[str, dict[str, str]] = {}
        self._file_issues: dict[tuple[str, str], dict[str, int]] = {}
        self.unmapped_ids: set[int] = set()  # raw ids seen in label images, absent from the tsv
        self.odd_files: list[str] = []  # examples of files with an unexpected extension case

    @property
    def id(self) -> str:
        """The folder, as the splits and the frame cache name the sequence."""
        return str(self.dir)

    # -- files ----------------------------------------------------------------------------
    def _listing(self, kind: str) -> dict[str, str]:
        """Frame name → file name of ``kind`` files with the expected extension in any case
        (the exact extension wins)."""
        with self._lock:
            if kind not in self._listings:
                ext = EXTENSIONS.get(kind, ".png")
                found: dict[str, str] = {}
                try:
                    entries = os.listdir(self.dir / kind)
                except OSError:
                    entries = []
                for f in sorted(entries):
                    stem, suffix = os.path.splitext(f)
                    if suffix.lower() == ext and (stem not in found or suffix == ext):
                        found[stem] = f
                self._listings[kind] = found
            return self._listings[kind]

    def path(self, kind: str, name: str) -> Path:
        """The ``kind`` file of frame ``name`` (``<n>.jpg`` for colour, ``.txt`` for poses,
        ``.png`` otherwise, or the same with the extension in another case)."""
        ext = EXTENSIONS.get(kind, ".png")
        exact = self.dir / kind / f"{name}{ext}"
        if kind != "color" and exact.is_file():
            return exact
        found = self._listing(kind).get(name)
        if found is None:
            return exact
        if not found.endswith(ext):
            self._note(kind, name, {"files_unexpected_extension": 1}, odd=f"{kind}/{found}")
        return self.dir / kind / found

    def files(self, name: str) -> list[Path]:
        """The frame's colour, depth, label and pose files (the frame cache's key)."""
        return [self.path(kind, name) for kind in ("color", "depth", "label-filt", "pose")]

    def _note(self, kind: str, name: str, counts: dict[str, int], odd: str | None = None,
              unmapped: Iterable[int] = ()) -> None:
        with self._lock:
            key = (kind, name)
            old = {k: v for k, v in self._file_issues.get(key, {}).items() if k not in counts}
            merged = old | {k: int(v) for k, v in counts.items() if v}
            if merged:
                self._file_issues[key] = merged
            else:
                self._file_issues.pop(key, None)
            if odd and len(self.odd_files) < 3 and odd not in self.odd_files:
                self.odd_files.append(odd)
            self.unmapped_ids.update(unmapped)

    @property
    def issues(self) -> dict[str, int]:
        """Counts of the tolerated data problems in the files read so far (non-zero only)."""
        with self._lock:
            return add_issues({}, sum(map(Counter, self._file_issues.values()), Counter()))

    def issues_of(self, names: Iterable[str]) -> dict[str, int]:
        """:attr:`issues` of some frames only."""
        names = set(names)
        with self._lock:
            total: dict[str, int] = {}
            for (_, name), counts in self._file_issues.items():
                if name in names:
                    add_issues(total, counts)
            return total

    def describe_issues(self, counts: dict[str, int] | None = None,
                        frames: int | None = None) -> str | None:
        return describe_issues(self.name, self.issues if counts is None else counts, frames,
                               self.unmapped_ids, self.odd_files, self._labels_tsv.name)

    def warn_issues(self) -> dict[str, int]:
        """Log the data problems found so far, once per scene; returns their counts."""
        counts = self.issues
        msg = self.describe_issues(counts)
        if msg and _first_time((self.dir, msg)):
            log.warning("%s", msg)
        return counts

    # -- metadata -------------------------------------------------------------------------
    @cached_property
    def frames(self) -> list[str]:
        """All frame names, sorted numerically (names are unpadded integers)."""
        color = self.dir / "color"
        listing = self._listing("color")
        if not listing:
            try:
                others = sorted(os.listdir(color))
            except OSError:
                others = []
            found = f"it holds {len(others)} other files, e.g. {others[:3]}" if others \
                else "it is empty"
            raise UserError(f"{color} has no colour frames <n>.jpg ({found}); export the "
                            "scene's frames there, or remove the scene folder")
        names = list(listing)
        bad = [n for n in names if not n.isdigit()]
        if bad:
            raise UserError(f"{color}: frame names must be integers, got {bad[:3]}")
        for n, f in listing.items():
            if not f.endswith(".jpg"):
                self._note("color", n, {"files_unexpected_extension": 1}, odd=f"color/{f}")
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

    @property
    def labels_tsv(self) -> Path:
        """The label tsv this scene's raw ids are mapped with (when it reads one)."""
        return self._labels_tsv

    @property
    def label_table(self) -> LabelTable:
        if self._label_table is None:
            self._label_table = read_label_table(self._labels_tsv)
        return self._label_table

    @property
    def label_map(self) -> np.ndarray:
        return self.label_table.lut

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
        """Frames with a finite pose; invalid ones are counted and logged (once per sequence
        and process: a run splits each sequence in several places)."""
        valid = [n for n, p in self.poses.items() if p is not None]
        skipped = len(self.frames) - len(valid)
        if skipped and _first_time((self.dir, "invalid pose", skipped)):
            log.info("%s: skipping %d frame(s) with invalid pose", self.name, skipped)
        return valid

    def color(self, name: str) -> np.ndarray:
        path = self.path("color", name)
        im = _load_image(path, "colour image")
        if im.ndim != 3 or im.shape[2] != 3:
            raise BadFrameError(f"{path}: expected RGB, got shape {im.shape}")
        return im

    def check_depth(self, name: str) -> None:
        """Open the depth PNG's header only: :class:`BadFrameError` if it is missing or not an
        image, an 8-bit one is counted (``depth_8bit_frames``)."""
        path = self.path("depth", name)
        if not path.is_file():
            raise BadFrameError(f"{path}: depth image is missing. Restore it, or set "
                                "data.on_bad_frame=skip")
        try:
            with Image.open(path) as im:
                mode = im.mode
        except OSError as e:
            raise BadFrameError(f"{path}: depth image is corrupt ({e}). Re-export it, or set "
                                "data.on_bad_frame=skip") from None
        self._note("depth", name, {"depth_8bit_frames": int(mode in ("1", "L", "P", "LA"))})

    def depth(self, name: str) -> np.ndarray:
        path = self.path("depth", name)
        d = _load_image(path, "depth image")
        if d.ndim != 2 or d.shape != self.depth_size:
            raise BadFrameError(f"{path}: expected {self.depth_size} depth, got {d.shape}")
        self._note("depth", name, {"depth_8bit_frames": int(d.dtype == np.uint8)})
        return d.astype(np.float32) / 1000.0

    def label(self, name: str) -> np.ndarray:
        """NYU40 ids (uint8) at colour resolution; raw ids the tsv does not list read as 0 (and
        are counted: :attr:`issues`)."""
        path = self.path("label-filt", name)
        raw = _load_image(path, "label image")
        if raw.shape != self.color_size:
            raise BadFrameError(f"{path}: expected {self.color_size} labels, got {raw.shape}")
        labels, counts, unmapped = self.label_table.apply(raw)
        self._note("label-filt", name, counts, unmapped=unmapped)
        return labels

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
    table = read_label_table(Path(root) / LABELS_TSV)
    return [ScanNetScene(d, label_map=table) for d in dirs]


def list_scenes(root: str | Path) -> list[str]:
    """Scene ids (``sceneXXXX``) present under ``<root>/scans``."""
    scans = Path(root) / "scans"
    if not scans.is_dir():
        raise UserError(
            f"{scans} does not exist. Run `scenecl generate --config ... --out {root}` "
            "or point data.root at a ScanNet export"
        )
    return sorted({p.name.rsplit("_", 1)[0] for p in scans.iterdir() if p.is_dir()})


class ScanNetReader(SceneReader):
    """``data.source: scannet``: a ScanNet export under ``data.root`` (the layout: this module's
    docstring); a :class:`scenecl.benchmark.data.reader.SceneReader`."""

    def __init__(self, cfg):
        self.root = project_path(cfg.data.root)
        # each folder opened once (it lists its files once and counts what it reads), a few
        # hundred at a time
        self._open = lru_cache(maxsize=256)(ScanNetScene)

    def prepare(self) -> None:
        if not (self.root / "scans").is_dir():
            raise UserError(
                f"no ScanNet export at {self.root} (expected {self.root}/scans/<scene>/...). "
                "Set data.root to your export; see README 'Real ScanNet'"
            )

    def pool_scenes(self) -> list[str]:
        """The scenes under ``<root>/scans``, less those the generator wrote as adaptation
        scenes (they carry the synthetic domain shift; generated data reads as ScanNet too)."""
        return [s for s in list_scenes(self.root) if not self._generated_for_adaptation(s)]

    # ScanNetScene has the protocol's attributes as properties, which mypy does not take for the
    # protocol's plain (settable) ones
    def sequences(self, scene: str) -> list[RGBDSequence]:
        return cast(list[RGBDSequence], scene_sequences(self.root, scene))

    def sequence(self, id: str) -> RGBDSequence:
        return cast(RGBDSequence, self._open(id))

    def _generated_for_adaptation(self, scene: str) -> bool:
        stats = read_stats(self.root / "scans" / f"{scene}_00") or {}
        return stats.get("generator", {}).get("kind") == "adaptation"
