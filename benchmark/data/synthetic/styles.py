"""Style palettes, lighting and the domain shift between pre-training rooms and adaptation scenes.

Every part of an object names a *material family* ("wall", "bedding", "sofa_fabric", ...).
Each family has **source** variants (the pre-training style) and **target** variants (the
adaptation style): the same classes in other plausible colours, textures and finishes — a navy
fabric sofa becomes a mustard one or brown leather, light oak turns to walnut, daylight to
warm evening lamps. Classes never swap appearance with each other, so shape and context stay
informative and a pre-trained network is worse on the target style, not clueless.

The shift factors that act here (:mod:`.shift`): ``materials`` is the probability that a
material comes from the target variants (else from the source ones), ``illumination``
interpolates the lighting parameters towards a target draw, and ``view_dependent`` adds gloss.

Calibration of the materials share, with Fast-SCNN trained (128×160, ~11 epochs) on 32 pool
rooms and tested on five new rooms (pixel accuracy / mIoU; "wall" everywhere scores 0.48): no
shift 0.69 / 0.27; lighting alone 0.71 / 0.28 (auto exposure and white balance absorb it); share
0.3 + lighting 0.61 / 0.22; share 0.5 without lighting 0.52 / 0.16; share 1 + lighting 0.47 /
0.10, no better than chance in accuracy. Beyond about 0.3 the scenes stop being the same task.
"""

from __future__ import annotations

import colorsys
from dataclasses import dataclass

import numpy as np

from scenecl.benchmark.data.synthetic.rooms import Room
from scenecl.benchmark.data.synthetic.shift import BROAD_SHININESS, GLOSS, Shift
from scenecl.benchmark.data.synthetic.textures import Material, srgb_to_linear


@dataclass(frozen=True)
class Variant:
    pattern: str
    colors: tuple[str, ...]  # sRGB hex; one is picked per material
    color2: tuple[str, ...] | float = 0.7  # second colour(s), or a darkening factor of the first
    scale: tuple[float, float] = (0.05, 0.1)
    specular: tuple[float, float] = (0.02, 0.08)
    shininess: float = 20.0
    depth_dropout: float = 0.0
    emission: float = 0.0  # emitted radiance, in units of the material colour


def V(pattern, colors, color2=0.7, scale=(0.05, 0.1), specular=(0.02, 0.08), shininess=20.0,
      depth_dropout=0.0, emission=0.0) -> Variant:
    return Variant(pattern, tuple(colors.split()), tuple(color2.split())
                   if isinstance(color2, str) else color2, scale, specular, shininess,
                   depth_dropout, emission)


# family → (source variants, target variants)
FAMILIES: dict[str, tuple[tuple[Variant, ...], tuple[Variant, ...]]] = {
    "wall": (
        (V("paint", "f1eee6 dcdcda e9dcc6 d7d1c6"),),
        (V("paint", "c6d9ea c3d2b4 efcab0 e3c6d4"),
         V("stripes", "e6dccb d6e0e6", "c9b59a a7bccb", scale=(0.12, 0.25))),
    ),
    "floor": (
        (V("planks", "c9a475 bf9a6a", "9d7a4f 8f6c43", scale=(0.015, 0.02)),
         V("carpet", "8a8a87 a49c8a 6f7478", 0.8, scale=(0.004, 0.006))),
        (V("planks", "6b4a31 7a5236", "45301f 4f3522", scale=(0.012, 0.018), specular=(0.1, 0.2)),
         V("checker", "e2e2dc d8d0c0", "474747 6a5a4a", scale=(0.25, 0.4), specular=(0.15, 0.3),
           shininess=60.0),
         V("tiles", "b1613b 9a6a50", 0.85, scale=(0.25, 0.35), specular=(0.1, 0.2))),
    ),
    "ceiling": ((V("paint", "f4f4f1"),), (V("paint", "f1e9da e5e7ee"),)),
    "wood": (
        (V("wood", "d8bc8f c59d6a", "b89a6d a47e4e", scale=(0.008, 0.015)),
         V("plain", "e8e8e3 d9d4c9", specular=(0.1, 0.2), shininess=40.0)),
        (V("wood", "6a3f27 8e4a2e", "48291a 65301c", scale=(0.008, 0.015), specular=(0.1, 0.25)),
         V("plain", "1f1f1f 2b2f38", specular=(0.3, 0.5), shininess=80.0)),
    ),
    "metal": (
        (V("plain", "2e2e2e 9c9c9c", specular=(0.3, 0.5), shininess=60.0),),
        (V("plain", "b08c4a c8c8c8", specular=(0.5, 0.7), shininess=90.0),),
    ),
    "sofa_fabric": (
        (V("fabric", "7f7f7f 2e3a5a c1b399 5d6b63", 0.8, scale=(0.006, 0.01)),),
        (V("fabric", "c8952c 2f5a3a 8a3b52", 0.8, scale=(0.006, 0.01)),
         V("leather", "6a3a22 2a2220", specular=(0.25, 0.4), shininess=40.0)),
    ),
    "bedding": (
        (V("fabric", "ececec b7cbe0 c8c8c8 e8e0d0", 0.85, scale=(0.005, 0.008)),),
        (V("stripes", "b03030 2a4a8a", "f0e8e0", scale=(0.06, 0.12)),
         V("fabric", "50525a a68fbf 4f7a5a", 0.85, scale=(0.005, 0.008))),
    ),
    "pillow": (
        (V("fabric", "f0f0f0 a0a0a0 9cb7d7 d9cbb0", 0.85, scale=(0.004, 0.007)),),
        (V("fabric", "e07a30 2a9a9a d0b020", 0.85, scale=(0.004, 0.007)),
         V("checker", "d04040 3a5ab0", "f0f0f0", scale=(0.04, 0.07))),
    ),
    "plastic": (
        (V("plain", "252525 3a3a3a ededed", specular=(0.2, 0.35), shininess=50.0),),
        (V("plain", "c0302a 4a9a40 e0b020 3070c0", specular=(0.3, 0.45), shininess=50.0),),
    ),
    "upholstery": (
        (V("fabric", "2a2a2a 2a3450 5a5a5a", 0.8, scale=(0.004, 0.006)),),
        (V("fabric", "9a2a2a 3a7a3a", 0.8, scale=(0.004, 0.006)),
         V("leather", "e8e6de 8a5a3a", specular=(0.25, 0.4), shininess=40.0)),
    ),
    "cabinet_paint": (
        (V("paint", "e6e6e2 c8c8c6 d8cdb8"),),
        (V("paint", "2e4a6a 6a7a4a 8a3a3a"),),
    ),
    "countertop": (
        (V("marble", "eaeae6", "9a9a9a", scale=(0.03, 0.06), specular=(0.2, 0.35), shininess=60.0),
         V("plain", "9a9a98 bdb8ae", specular=(0.1, 0.2))),
        (V("marble", "2e2e2e", "b0b0b0", scale=(0.03, 0.06), specular=(0.3, 0.45),
           shininess=80.0),
         V("wood", "c08a50", "9a6a3a", scale=(0.006, 0.01))),
    ),
    "screen": (
        (V("screen", "0a0a0c 101418", specular=(0.3, 0.5), shininess=2000.0, depth_dropout=0.5),),
        (V("screen", "0a0a0c 101418", specular=(0.3, 0.5), shininess=2000.0, depth_dropout=0.5),),
    ),
    "frame": (
        (V("plain", "f0f0f0 3a2a1e"),),
        (V("plain", "1a1a1a b8963c", specular=(0.2, 0.4), shininess=60.0),),
    ),
    "art": (
        (V("painting", "6f8fa8 a8b89a c8a878 8a6a5a", "e8e0d0 2a3a4a 4a5a3a",
           scale=(0.08, 0.2)),),
        (V("painting", "e04a3a f0c020 30a0d0 d040a0", "202020 f0f0f0 2a8a4a",
           scale=(0.05, 0.15)),),
    ),
    "curtain": (
        (V("fabric", "ede8df d0c09f cfd6dc", 0.8, scale=(0.004, 0.007)),),
        (V("fabric", "7a1e24 22305a 4a5a2a", 0.8, scale=(0.004, 0.007)),
         V("stripes", "2a4a8a c0a030", "ece6da", scale=(0.08, 0.15))),
    ),
    "door": (
        (V("paint", "eeeeea e4dfd4"), V("wood", "c9a473", "a4804f", scale=(0.01, 0.02))),
        (V("wood", "5a3622", "3a2214", scale=(0.01, 0.02)), V("paint", "5a6a7a 3a5a4a")),
    ),
    "glass": (
        (V("glass", "bcd7f0 d8e6f2", specular=(0.6, 0.8), shininess=200.0, depth_dropout=0.85,
           emission=2.2),),
        (V("glass", "7f93b5 a3aec8 c8a890", specular=(0.6, 0.8), shininess=200.0,
           depth_dropout=0.85, emission=1.2),),
    ),
    "book": (
        (V("plain", "23335a 6a1e22 2a4a2e d8ccb0 1e1e1e e6e2da 5a4a3a", specular=(0.05, 0.15)),),
        (V("plain", "f0a0b0 f0d040 50c8d8 f08030 a0d040 b070e0", specular=(0.05, 0.15)),),
    ),
    "cardboard": (
        (V("paint", "b08a5a a47e50"),),
        (V("plain", "eaeaea 3a6ab0 d0d0c8", specular=(0.2, 0.3), shininess=40.0),),
    ),
    "lampshade": (
        (V("fabric", "f0e6d0 ece8e0", 0.9, scale=(0.003, 0.005), emission=0.6),),
        (V("fabric", "c04040 40a060 e0b050", 0.9, scale=(0.003, 0.005), emission=0.6),),
    ),
    "rug": (
        (V("carpet", "8a8a8a c0b090 7a6a5a", 0.75, scale=(0.003, 0.005)),),
        (V("stripes", "a03030 2a3a7a", "e0d8c0", scale=(0.15, 0.3)),
         V("checker", "6a2a2a 2a4a6a", "d0c8b0", scale=(0.15, 0.3))),
    ),
    "leaves": ((V("fabric", "3a7a30 4a8a3a", 0.6, scale=(0.02, 0.04)),),
               (V("fabric", "2a5a2a 6a8a2a", 0.6, scale=(0.02, 0.04)),)),
    "pot": ((V("plain", "b0603a e8e4dc"),), (V("plain", "2a2a2a 4a6a8a", specular=(0.2, 0.4)),)),
    "white_plastic": ((V("plain", "f0f0ee"),), (V("plain", "ecebe6"),)),
    "light": ((V("plain", "fafaf6", emission=3.0),), (V("plain", "fff2dc", emission=3.0),)),
    "whiteboard": ((V("plain", "f4f4f4", specular=(0.4, 0.6), shininess=80.0),),
                   (V("plain", "f4f4f4", specular=(0.4, 0.6), shininess=80.0),)),
    "radiator": ((V("paint", "eeeeee"),), (V("paint", "9a9a9a c8b8a0"),)),
    "ceramic": ((V("plain", "f0f0f0 d0d8e0", specular=(0.3, 0.5), shininess=80.0),),
                (V("plain", "c03a3a 3a5ac0 f0c040", specular=(0.3, 0.5), shininess=80.0),)),
}


def _hex(c: str) -> np.ndarray:
    return np.array([int(c[i: i + 2], 16) for i in (0, 2, 4)], float) / 255.0


def _jitter(srgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    h, s, v = colorsys.rgb_to_hsv(*srgb)
    h = (h + rng.normal(0, 0.015)) % 1.0
    s = float(np.clip(s * rng.uniform(0.85, 1.15), 0, 1))
    v = float(np.clip(v * rng.uniform(0.88, 1.08), 0, 1))
    return np.array(colorsys.hsv_to_rgb(h, s, v))


def sample_material(family: str, rng: np.random.Generator, shift: Shift) -> Material:
    """One material of ``family``: a target variant with probability ``shift.materials``,
    glossier by ``shift.view_dependent``."""
    try:
        source, target = FAMILIES[family]
    except KeyError:
        raise KeyError(f"unknown material family {family!r}") from None
    pool = target if rng.random() < shift.materials else source
    v = pool[rng.integers(len(pool))]
    c1 = _jitter(_hex(v.colors[rng.integers(len(v.colors))]), rng)
    if isinstance(v.color2, tuple):
        c2 = _jitter(_hex(v.color2[rng.integers(len(v.color2))]), rng)
    else:
        c2 = c1 * v.color2
    lin1 = srgb_to_linear(c1)
    g = shift.view_dependent if family in GLOSS else 0.0
    axis = np.zeros(3)
    axis[rng.integers(2)] = 1.0
    return Material(
        pattern=v.pattern,
        color=lin1,
        color2=srgb_to_linear(c2),
        scale=float(rng.uniform(*v.scale)),
        axis=axis,
        offset=rng.uniform(0, 50, 3),
        specular=float(rng.uniform(*v.specular)) + g * GLOSS.get(family, 0.0),
        shininess=float(v.shininess ** (1 - g) * min(v.shininess, BROAD_SHININESS) ** g),
        emission=lin1 * v.emission,
        depth_dropout=v.depth_dropout,
    )


def blackbody_rgb(kelvin: float) -> np.ndarray:
    """Linear RGB of a black body (Planck at 610/550/465 nm), white at 6500 K, luminance 1."""
    lam = np.array([610e-9, 550e-9, 465e-9])
    h, c, k = 6.626e-34, 2.998e8, 1.381e-23

    def planck(t):
        return 1.0 / (lam**5 * (np.exp(h * c / (lam * k * t)) - 1.0))

    rgb = planck(kelvin) / planck(6500.0)
    return rgb / (rgb @ [0.2126, 0.7152, 0.0722])


@dataclass(frozen=True)
class Lighting:
    """Light of one room. Colours are linear RGB with luminance 1; intensities scale them."""

    main_color: np.ndarray
    main_intensity: float
    ambient: float
    lamp_color: np.ndarray
    lamp_intensity: float
    window_intensity: float


def _lighting_params(rng: np.random.Generator, target: bool) -> np.ndarray:
    if target:  # warm, dim evening light with harder contrast and dim windows
        return np.array([1e6 / rng.uniform(2600, 3300), rng.uniform(0.6, 0.85),
                         rng.uniform(0.1, 0.18),
                         1e6 / rng.uniform(2200, 2700), rng.uniform(0.5, 0.9),
                         rng.uniform(0.3, 0.6)])
    return np.array([1e6 / rng.uniform(4300, 6500), rng.uniform(1.0, 1.3),
                     rng.uniform(0.25, 0.4),
                     1e6 / rng.uniform(2700, 3200), rng.uniform(0.3, 0.6),
                     rng.uniform(0.8, 1.2)])


def sample_lighting(rng: np.random.Generator, shift: float) -> Lighting:
    """Source lighting interpolated towards a target draw by ``shift`` (the illumination
    factor; colour in mireds)."""
    p = (1 - shift) * _lighting_params(rng, False) + shift * _lighting_params(rng, True)
    return Lighting(
        main_color=blackbody_rgb(1e6 / p[0]),
        main_intensity=float(p[1]),
        ambient=float(p[2]),
        lamp_color=blackbody_rgb(1e6 / p[3]),
        lamp_intensity=float(p[4]),
        window_intensity=float(p[5]),
    )


def assign_materials(room: Room, rng: np.random.Generator, shift: Shift
                     ) -> tuple[list[Material], list[list[int]]]:
    """Materials of a room: one per (family, object or style key, part group).

    Returns the materials and, per object, the material index of each of its parts.
    """
    index: dict[tuple[str, str, str], int] = {}
    materials: list[Material] = []
    per_object = []
    for i, obj in enumerate(room.objects):
        owner = obj.style_key or f"#{i}"
        ids = []
        for part in obj.parts:
            key = (part.family, owner, part.group)
            if key not in index:
                index[key] = len(materials)
                materials.append(sample_material(part.family, rng, shift))
            ids.append(index[key])
        per_object.append(ids)
    return materials, per_object
