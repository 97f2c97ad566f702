"""Solid (3D) procedural textures: albedo as a function of the world-space hit point.

Because a texture is a function of the 3D point, not of image coordinates, a surface looks the
same from every view — as real surfaces do — while lighting, exposure, blur and noise change
from frame to frame. All functions are vectorised over points; the only Python loop is over
the materials visible in a frame.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# periodic lattice of random values for value noise (fixed: textures must not depend on seeds
# other than the material's own offset)
_LATTICE_BITS = 5
_LATTICE_N = 1 << _LATTICE_BITS
_LATTICE = np.random.default_rng(20220401).random(_LATTICE_N**3).astype(np.float32)

PATTERNS = (
    "plain", "paint", "wood", "planks", "fabric", "carpet", "tiles", "checker", "stripes",
    "marble", "leather", "glass", "screen", "painting",
)


@dataclass
class Material:
    """Appearance of one part. Colours are linear RGB in [0, 1]."""

    pattern: str
    color: np.ndarray
    color2: np.ndarray
    scale: float = 0.1  # pattern period in metres
    axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    offset: np.ndarray = field(default_factory=lambda: np.zeros(3))
    specular: float = 0.05
    shininess: float = 20.0
    emission: np.ndarray = field(default_factory=lambda: np.zeros(3))
    depth_dropout: float = 0.0  # probability of a missing depth reading (glass, screens)

    def __post_init__(self):
        if self.pattern not in PATTERNS:
            raise ValueError(f"unknown pattern {self.pattern!r}; one of {PATTERNS}")


def value_noise(p: np.ndarray) -> np.ndarray:
    """Smooth 3D value noise in [0, 1] at points ``p`` (3, N), unit lattice spacing."""
    p = np.asarray(p, np.float32)
    i = np.floor(p)
    f = p - i
    f = f * f * (3.0 - 2.0 * f)
    i = i.astype(np.int32) & (_LATTICE_N - 1)
    j = (i + 1) & (_LATTICE_N - 1)
    m = _LATTICE_BITS
    xs = (i[0] << (2 * m), j[0] << (2 * m))
    ys = (i[1] << m, j[1] << m)
    zs = (i[2], j[2])
    fx, fy, fz = f

    def lerp(a, b, t):
        return a + (b - a) * t

    def plane(x):
        y0 = lerp(_LATTICE[x + ys[0] + zs[0]], _LATTICE[x + ys[0] + zs[1]], fz)
        y1 = lerp(_LATTICE[x + ys[1] + zs[0]], _LATTICE[x + ys[1] + zs[1]], fz)
        return lerp(y0, y1, fy)

    return lerp(plane(xs[0]), plane(xs[1]), fx)


def _in_plane_axes(n: np.ndarray) -> np.ndarray:
    """Per point, a (3, N) mask of the two world axes that vary along the surface."""
    dominant = np.abs(n).argmax(0)
    return np.arange(3)[:, None] != dominant[None, :]


def _mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    return (a[:, None] + (b - a)[:, None] * t[None, :]).astype(np.float32)


def _wood_rings(q: np.ndarray, m: Material) -> np.ndarray:
    """Ring pattern in [0, 1]: distance from a log axis along ``m.axis``, warped by noise."""
    axis = (m.axis / np.linalg.norm(m.axis)).astype(np.float32)
    along = axis @ q
    across = q - axis[:, None] * along[None, :]
    r = np.sqrt((across * across).sum(0))
    # noise stretched along the grain: rings wobble slowly along the board, fast across it
    warp = value_noise(across * 4.0 + axis[:, None] * (along * 0.6)[None, :])
    rings = (r / m.scale + 2.5 * warp) % 1.0
    return rings**3


def albedo(m: Material, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Albedo (3, N) of material ``m`` at world points ``p`` (3, N) with normals ``n`` (3, N)."""
    q = p + m.offset.astype(np.float32)[:, None]
    pat = m.pattern
    if pat in ("plain", "glass", "screen"):
        return np.repeat(m.color.astype(np.float32)[:, None], p.shape[1], 1)
    if pat == "paint":
        t = value_noise(q / 0.4)
        return (m.color.astype(np.float32)[:, None] * (0.93 + 0.14 * t[None, :]))
    if pat == "wood":
        return _mix(m.color, m.color2, _wood_rings(q, m))
    if pat == "planks":
        axis = int(np.abs(m.axis).argmax())
        other = 1 - axis if axis < 2 else 0
        width = m.scale * 8.0  # plank width; planks are 7 widths long, rows staggered
        across = q[other] / width
        plank = np.floor(across)
        along = (q[axis] + 0.37 * width * 7.0 * plank) / (width * 7.0)
        tint = value_noise(np.stack([plank * 7.1, np.floor(along) * 3.3, plank * 0.0]))
        seam = np.abs(across - np.round(across)) < 0.02
        seam |= np.abs(along - np.round(along)) < 0.003
        c = _mix(m.color, m.color2, 0.6 * _wood_rings(q, m) + 0.4 * tint)
        return c * np.where(seam, np.float32(0.55), np.float32(1.0))[None, :]
    if pat in ("fabric", "carpet"):
        k = np.float32(2 * np.pi / m.scale)
        weave = 0.5 + (np.sin(k * q[0]) + np.sin(k * q[1]) + np.sin(k * q[2])) / 6
        amp = 0.35 if pat == "carpet" else 0.18
        mottle = value_noise(q / (m.scale * 6))
        return _mix(m.color, m.color2, np.clip((1 - amp) * mottle + amp * weave, 0, 1))
    if pat in ("tiles", "checker"):
        g = q / m.scale
        in_plane = _in_plane_axes(n)
        cells = np.floor(g) * in_plane
        if pat == "checker":
            t = (cells.sum(0) % 2).astype(np.float32)
        else:
            t = value_noise(cells * 1.7 + 0.5) * 0.35
        c = _mix(m.color, m.color2, t)
        d = np.where(in_plane, np.abs(g - np.round(g)), 1.0)
        grout = (d.min(0) < 0.03)[None, :]
        grout_c = (m.color * 0.55 + 0.08).astype(np.float32)[:, None]
        return np.where(grout, grout_c, c)
    if pat == "stripes":
        s = (m.axis.astype(np.float32) @ q) / m.scale
        t = np.clip((np.abs((s % 1.0) - 0.5) - 0.22) * 12 + 0.5, 0, 1)
        return _mix(m.color, m.color2, t)
    if pat == "marble":
        turb = value_noise(q / 0.15) + 0.5 * value_noise(q / 0.05)
        v = np.abs(np.sin((m.axis.astype(np.float32) @ q) / m.scale + 5.0 * turb)) ** 0.25
        return _mix(m.color2, m.color, v)
    if pat == "leather":
        t = value_noise(q / 0.02) * 0.6 + value_noise(q / 0.25) * 0.4
        return m.color.astype(np.float32)[:, None] * (0.8 + 0.35 * t[None, :])
    if pat == "painting":
        a = value_noise(q / m.scale)
        b = value_noise(q / (m.scale * 0.4) + 11.0) ** 4
        c = _mix(m.color, m.color2, np.clip(a * 1.6 - 0.3, 0, 1))
        third = (m.color2[::-1] * 0.9 + 0.05).astype(np.float32)[:, None]
        return c * (1 - b[None, :]) + third * b[None, :]
    raise AssertionError(pat)


def srgb_to_linear(c) -> np.ndarray:
    c = np.asarray(c, np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    c = np.clip(c, 0.0, 1.0)
    return np.where(c <= 0.0031308, c * 12.92, 1.055 * np.power(c, 1 / 2.4) - 0.055)
