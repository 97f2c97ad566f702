"""Triangle-mesh primitives (boxes, cylinders, frusta, folded sheets) for procedural furniture.

Every triangle carries a *plane index* local to its shape (the two triangles of a box face share
one), so the renderer knows which neighbouring pixels lie on one flat face and may be
interpolated instead of ray cast (see :mod:`render`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Shape:
    vertices: np.ndarray  # (V, 3) float64
    triangles: np.ndarray  # (T, 3) int64
    planes: np.ndarray  # (T,) int64, plane index within this shape

    @property
    def num_planes(self) -> int:
        return int(self.planes.max()) + 1 if len(self.planes) else 0

    def moved(self, yaw: float = 0.0, offset=(0.0, 0.0, 0.0)) -> Shape:
        """Rotate about +z by ``yaw`` (radians) then translate."""
        c, s = np.cos(yaw), np.sin(yaw)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        return Shape(self.vertices @ rot.T + np.asarray(offset, float), self.triangles, self.planes)


# unit cube corners and its 6 faces as two triangles each
_CUBE = np.array(
    [[x, y, z] for z in (-0.5, 0.5) for y in (-0.5, 0.5) for x in (-0.5, 0.5)], dtype=float
)
_CUBE_FACES = np.array(
    [
        [0, 2, 3, 1],  # z-
        [4, 5, 7, 6],  # z+
        [0, 1, 5, 4],  # y-
        [2, 6, 7, 3],  # y+
        [0, 4, 6, 2],  # x-
        [1, 3, 7, 5],  # x+
    ]
)


def _quads_to_triangles(quads: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    tris = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    planes = np.tile(np.arange(len(quads)), 2)
    order = np.argsort(planes, kind="stable")
    return tris[order], planes[order]


def box(size, center=(0.0, 0.0, 0.0)) -> Shape:
    """Axis-aligned box of ``size`` (sx, sy, sz) centred at ``center``."""
    tris, planes = _quads_to_triangles(_CUBE_FACES)
    return Shape(_CUBE * np.asarray(size, float) + np.asarray(center, float), tris, planes)


def box_on(size, x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Shape:
    """Box whose bottom face is at height ``z`` (centre x, y): furniture stands on things."""
    return box(size, (x, y, z + size[2] / 2))


def frustum(r_bottom: float, r_top: float, height: float, center=(0.0, 0.0, 0.0),
            segments: int = 16, caps: bool = True) -> Shape:
    """Vertical truncated cone (a cylinder when radii match), base centred at ``center``."""
    a = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = np.stack([np.cos(a), np.sin(a), np.zeros_like(a)], 1)
    bottom = ring * [r_bottom, r_bottom, 0]
    top = ring * [r_top, r_top, 0] + [0, 0, height]
    verts = [bottom, top]
    i = np.arange(segments)
    j = (i + 1) % segments
    side = np.stack([i, j, segments + j, segments + i], 1)
    tris, planes = _quads_to_triangles(side)
    tris_l, planes_l = [tris], [planes]
    if caps:
        c0, c1 = 2 * segments, 2 * segments + 1
        verts += [np.array([[0, 0, 0], [0, 0, height]], float)]
        tris_l += [np.stack([np.full(segments, c0), j, i], 1),
                   np.stack([np.full(segments, c1), segments + i, segments + j], 1)]
        planes_l += [np.full(segments, segments), np.full(segments, segments + 1)]
    v = np.concatenate(verts) + np.asarray(center, float)
    return Shape(v, np.concatenate(tris_l), np.concatenate(planes_l))


def cylinder(radius: float, height: float, center=(0.0, 0.0, 0.0), segments: int = 16) -> Shape:
    return frustum(radius, radius, height, center, segments)


def folded_sheet(width: float, height: float, depth: float, folds: int,
                 center=(0.0, 0.0, 0.0)) -> Shape:
    """A hanging curtain: a zig-zag sheet in the x-z plane, folds ``depth`` deep along y."""
    n = 2 * folds + 1
    x = np.linspace(-width / 2, width / 2, n)
    y = np.where(np.arange(n) % 2 == 0, -depth / 2, depth / 2)
    lower = np.stack([x, y, np.zeros(n)], 1)
    upper = lower + [0, 0, height]
    i = np.arange(n - 1)
    quads = np.stack([i, i + 1, n + i + 1, n + i], 1)
    tris, planes = _quads_to_triangles(quads)
    v = np.concatenate([lower, upper]) + np.asarray(center, float) - [0, 0, height / 2]
    return Shape(v, tris, planes)
