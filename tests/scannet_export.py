"""A tiny ScanNet export in the official layout, from box rooms ray-cast analytically.

Written exactly as ScanNet's SensReader and ``label-filt`` unpacking leave it (README "Real
ScanNet", DESIGN.md "Conventions")::

    <root>/scannetv2-labels.combined.tsv       raw ScanNet ids -> nyu40id (ids are not NYU40)
    <root>/scans/<scene>_NN/color/<n>.jpg      1296x968, its own intrinsics
                           /depth/<n>.png      640x480 uint16 mm, its own intrinsics
                           /pose/<n>.txt       4x4 camera-to-world; all -inf where tracking failed
                           /intrinsic/intrinsic_{color,depth}.txt, extrinsic_{color,depth}.txt
                           /label-filt/<n>.png uint16 raw ids at colour resolution

Every sequence is an axis-aligned room (floor, ceiling, walls) with a few axis-aligned pieces of
furniture, seen from a camera that turns and drifts inside it. Colour, labels and depth are cast
from the same geometry with their own intrinsics and resolutions and share the pose, so fusing
ground truth in 3D and rendering it back (GT-Pse) must reproduce it.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from PIL import Image

COLOR_SIZE = (968, 1296)  # (h, w) of ScanNet's colour camera
DEPTH_SIZE = (480, 640)
# ScanNet-like intrinsics: the two cameras have different focal lengths and principal points
K_COLOR = np.array([[1169.6, 0.0, 646.3], [0.0, 1167.1, 489.9], [0.0, 0.0, 1.0]])
K_DEPTH = np.array([[577.9, 0.0, 319.5], [0.0, 577.9, 239.5], [0.0, 0.0, 1.0]])

# raw ScanNet id, raw category, nyu40 id ("" = none). Several ids share a class, one id is
# above 255 (uint16 labels), one maps to nothing; RAW_UNLISTED is absent from the tsv.
TSV_ROWS = (
    (1, "wall", 1),
    (2, "chair", 5),
    (3, "floor", 2),
    (4, "table", 7),
    (5, "door", 8),
    (6, "couch", 6),
    (7, "cabinet", 3),
    (11, "bed", 4),
    (41, "ceiling", 22),
    (1163, "office chair", 5),
    (300, "ceiling light", ""),
)
RAW_UNLISTED = 2000  # a "poster": not in the tsv, so unlabeled (0)
NYU40_OF_RAW = {raw: (nyu or 0) for raw, _, nyu in TSV_ROWS} | {RAW_UNLISTED: 0}
TSV_HEADER = ("id", "raw_category", "category", "count", "nyu40id", "eigen13id", "nyu40class",
              "mpcat40index", "mpcat40")  # fmt: skip
NYU40_NAME = {1: "wall", 2: "floor", 3: "cabinet", 4: "bed", 5: "chair", 6: "sofa", 7: "table",
              8: "door", 22: "ceiling"}  # fmt: skip

RAW_COLOR = {  # RGB albedo of each raw category
    1: (200, 190, 170), 3: (120, 80, 50), 41: (235, 235, 240), 2: (200, 40, 40),
    1163: (180, 60, 60), 4: (60, 160, 60), 5: (60, 60, 170), 6: (190, 150, 40),
    7: (120, 40, 140), 11: (40, 170, 190), 300: (255, 255, 200), RAW_UNLISTED: (20, 20, 20),
}  # fmt: skip
FURNITURE = (  # raw id, size (x, y, z) in metres; placed on the floor unless noted
    (11, (1.4, 2.0, 0.5)), (4, (1.0, 0.7, 0.75)), (2, (0.45, 0.45, 0.9)),
    (1163, (0.5, 0.5, 1.0)), (6, (1.8, 0.8, 0.8)), (7, (0.6, 0.5, 1.8)),
)  # fmt: skip


@dataclass
class Room:
    size: np.ndarray  # (3,) extent of [0, size] in x, y, z (z up)
    boxes: list[tuple[int, np.ndarray, np.ndarray]] = field(default_factory=list)  # raw, lo, hi


def make_room(number: int) -> Room:
    """A room that depends only on the scene number."""
    rng = np.random.default_rng([7, number])
    room = Room(np.array([rng.uniform(3.6, 4.4), rng.uniform(3.2, 4.0), 2.6]))
    W, D, H = room.size
    # a door and a poster on the walls, a lamp on the ceiling: thin boxes
    x = rng.uniform(0.5, W - 1.5)
    room.boxes.append((5, np.array([x, D - 0.04, 0.0]), np.array([x + 0.9, D, 2.05])))
    y = rng.uniform(0.8, D - 1.6)
    room.boxes.append((RAW_UNLISTED, np.array([0.0, y, 1.1]), np.array([0.03, y + 0.8, 1.7])))
    room.boxes.append((300, np.array([W / 2 - 0.3, D / 2 - 0.3, H - 0.05]),
                       np.array([W / 2 + 0.3, D / 2 + 0.3, H])))  # fmt: skip
    # furniture along the walls, leaving the middle free for the camera
    slots = [(0.1, 0.1), (W - 0.1, 0.1), (0.1, D - 0.1), (W - 0.1, D - 0.1), (W / 2, 0.1)]
    order = rng.permutation(len(FURNITURE))[:4]
    for slot, k in zip(slots, order, strict=False):
        raw, s = FURNITURE[k]
        s = np.array(s) * rng.uniform(0.85, 1.15, 3)
        sx, sy = slot
        x0 = min(max(sx - s[0] / 2, 0.05), W - 0.05 - s[0])
        y0 = min(max(sy - s[1] / 2, 0.05), D - 0.05 - s[1])
        room.boxes.append((raw, np.array([x0, y0, 0.0]), np.array([x0 + s[0], y0 + s[1], s[2]])))
    return room


def look_pose(eye: np.ndarray, yaw: float, pitch: float) -> np.ndarray:
    """Camera-to-world pose (OpenCV camera: x right, y down, z forward) in a z-up world."""
    fwd = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw), np.sin(pitch)])
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, fwd], axis=1)
    pose[:3, 3] = eye
    return pose


def trajectory(room: Room, frames: int, seq: int) -> list[np.ndarray]:
    """A pan of about 140° and most of the way back, with some drift: the last frames (the
    test split) see the room again from new positions. Different per sequence."""
    rng = np.random.default_rng([11, seq])
    W, D, _ = room.size
    start = rng.uniform(0, 2 * np.pi)
    t = np.linspace(0.0, 1.0, frames)
    yaws = start + np.deg2rad(140) * np.sin(0.85 * np.pi * t)
    eyes = np.stack([W / 2 + 0.3 * np.cos(2 * t + seq), D / 2 + 0.3 * np.sin(2 * t + seq),
                     1.4 + 0.1 * t], axis=1)  # fmt: skip
    pitch = np.deg2rad(-28 + 8 * np.sin(3 * t))
    return [look_pose(e, y, p) for e, y, p in zip(eyes, yaws, pitch, strict=True)]


def cast(room: Room, pose: np.ndarray, K: np.ndarray, size: tuple[int, int]):
    """z-depth (m), raw id, world point and face axis (0, 1, 2) of every pixel centre
    ``(j + 0.5, i + 0.5)`` (the mapping's pixel convention)."""
    h, w = size
    u, v = np.meshgrid(np.arange(w) + 0.5, np.arange(h) + 0.5)
    cam = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)])
    d = pose[:3, :3] @ cam.reshape(3, -1)  # (3, N) world directions; parameter = z-depth
    d[d == 0.0] = 1e-12  # no exactly axis-parallel rays: every slab has finite bounds
    o = pose[:3, 3]
    inv = 1.0 / d
    # the room's shell, from inside: the nearest exit
    far = [np.where(d[a] > 0, (room.size[a] - o[a]) * inv[a], -o[a] * inv[a]) for a in range(3)]
    t = np.minimum(np.minimum(far[0], far[1]), far[2])
    axis = np.where(t == far[2], 2, np.where(t == far[1], 1, 0))
    raw = np.where(axis == 2, np.where(d[2] < 0, 3, 41), 1)
    for rid, lo, hi in room.boxes:
        near, far = [], []
        for a in range(3):
            t1, t2 = (lo[a] - o[a]) * inv[a], (hi[a] - o[a]) * inv[a]
            near.append(np.minimum(t1, t2))
            far.append(np.maximum(t1, t2))
        tn = np.maximum(np.maximum(near[0], near[1]), near[2])
        hit = (tn > 1e-6) & (tn < t) & (tn <= np.minimum(np.minimum(far[0], far[1]), far[2]))
        if hit.any():
            t = np.where(hit, tn, t)
            raw = np.where(hit, rid, raw)
            face = np.where(tn == near[2], 2, np.where(tn == near[1], 1, 0))
            axis = np.where(hit, face, axis)
    points = (o[:, None] + d * t).T
    return (t.reshape(h, w), raw.reshape(h, w).astype(np.uint16), points.reshape(h, w, 3),
            axis.reshape(h, w))  # fmt: skip


def shade(raw: np.ndarray, points: np.ndarray, normal_axis: np.ndarray,
          rng: np.random.Generator) -> np.ndarray:
    """Albedo per category with a solid texture, lit per face orientation, plus sensor noise."""
    albedo = np.zeros((*raw.shape, 3), np.float32)
    for rid, c in RAW_COLOR.items():
        albedo[raw == rid] = c
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    texture = 1.0 + 0.12 * np.sin(9.0 * x + 5.0 * y) * np.cos(7.0 * z + 3.0 * y)
    planks = raw == 3  # a wooden floor
    texture = np.where(planks, 1.0 + 0.15 * (np.floor(4 * x) % 2), texture)
    light = np.array([0.75, 0.9, 1.0])[normal_axis]
    img = albedo * (texture * light)[..., None] + rng.normal(0.0, 4.0, albedo.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


def scaled(K: np.ndarray, div: int) -> np.ndarray:
    """The same camera at 1/div resolution (pixel edges on integer coordinates)."""
    K = K.copy()
    K[:2] /= div
    return K


def shrunk(size: tuple[int, int], div: int) -> tuple[int, int]:
    return size[0] // div, size[1] // div


def enlarge(a: np.ndarray, k: int) -> np.ndarray:
    return a.repeat(k, 0).repeat(k, 1)


def _matrix(m: np.ndarray) -> str:
    return "".join(" ".join(f"{v:g}" for v in row) + "\n" for row in m)


def write_label_tsv(root: Path) -> None:
    with (root / "scannetv2-labels.combined.tsv").open("w", newline="") as f:
        w = csv.writer(f, delimiter="\t", lineterminator="\n")
        w.writerow(TSV_HEADER)
        for raw, name, nyu in TSV_ROWS:
            w.writerow([raw, name, name, 10, nyu, "", NYU40_NAME.get(nyu, "") if nyu else "",
                        "", ""])  # fmt: skip


def write_sequence(root: Path, name: str, frames: int, invalid: tuple[int, ...] = (),
                   missing_depth: tuple[int, ...] = ()) -> Path:
    """One sequence ``scans/<name>``: ``invalid`` frames get all ``-inf`` poses and
    ``missing_depth`` frames no depth PNG."""
    number, seq = int(name[5:9]), int(name[10:12])
    room = make_room(number)
    rng = np.random.default_rng([13, number, seq])
    d = root / "scans" / name
    for sub in ("color", "depth", "pose", "intrinsic", "label-filt"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    for cam, K in (("color", K_COLOR), ("depth", K_DEPTH)):
        K4 = np.eye(4)
        K4[:3, :3] = K
        (d / "intrinsic" / f"intrinsic_{cam}.txt").write_text(_matrix(K4))
        (d / "intrinsic" / f"extrinsic_{cam}.txt").write_text(_matrix(np.eye(4)))
    for i, pose in enumerate(trajectory(room, frames, seq)):
        # cast at 1/4 (colour, labels) and 1/2 (depth) of the file resolutions and enlarged by
        # pixel repetition: files at ScanNet's sizes for a fraction of the rays
        _, raw, points, axis = cast(room, pose, scaled(K_COLOR, 4), shrunk(COLOR_SIZE, 4))
        color = enlarge(shade(raw, points, axis, rng), 4)
        Image.fromarray(color).save(d / "color" / f"{i}.jpg", quality=90)
        Image.fromarray(enlarge(raw, 4)).save(d / "label-filt" / f"{i}.png", compress_level=1)
        if i not in missing_depth:
            z, *_ = cast(room, pose, scaled(K_DEPTH, 2), shrunk(DEPTH_SIZE, 2))
            mm = enlarge(np.round(z * 1000.0), 2)
            mm[(mm > 65535) | (rng.random(mm.shape) < 0.01)] = 0  # dropouts read as missing
            Image.fromarray(mm.astype(np.uint16)).save(d / "depth" / f"{i}.png",
                                                       compress_level=1)
        m = np.full((4, 4), -np.inf) if i in invalid else pose
        (d / "pose" / f"{i}.txt").write_text(_matrix(m))
    return d


def nyu40(raw: np.ndarray) -> np.ndarray:
    """What a correct reader makes of raw ids (for checks)."""
    lut = np.zeros(RAW_UNLISTED + 1, np.uint8)
    for r, n in NYU40_OF_RAW.items():
        lut[r] = n
    return lut[raw]
