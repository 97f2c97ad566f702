"""Procedural indoor rooms: a shell (floor, walls, ceiling, door, windows) and furniture groups.

A room is a ``W × D × H`` box, x ∈ [0, W], y ∈ [0, D], z up from the floor at 0. Furniture is
built from primitives in a local frame (footprint centred at the origin, back at −y, front at
+y, standing on z = 0) as *groups* that belong together (a bed with pillows and night stands,
a desk with a monitor and a chair, a sofa with cushions and a coffee table, ...), then placed
with simple rules: against a wall with its back to it, clear of the door's swing, only low
furniture under windows, no overlapping footprints; pictures, TVs and whiteboards go on free
wall space above the furniture. Everything is drawn from ``rng``: a room is a pure function of
its random stream.

``build_room(rng) -> Room``; appearance is assigned separately (:mod:`styles`, :mod:`render`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from scenecl.benchmark.data.synthetic.shapes import (
    Shape,
    box,
    box_on,
    cylinder,
    folded_sheet,
    frustum,
)

ROOM_WIDTH = (3.5, 6.0)
ROOM_DEPTH = (3.0, 5.0)
ROOM_HEIGHT = (2.4, 2.8)
SCENE_TYPES = ("bedroom", "living room", "office", "kitchen")


@dataclass
class Part:
    shape: Shape
    family: str  # material family, see styles.FAMILIES
    group: str = ""  # parts of one object with equal (family, group) share a material


@dataclass
class SceneObject:
    category: str  # raw category, see categories.RAW_CATEGORIES
    parts: list[Part]
    style_key: str | None = None  # objects with equal keys share materials (a set of chairs)
    annotated: bool = True  # False: left unlabeled (raw id 0) as in ScanNet's annotations
    light: np.ndarray | None = None  # bulb position of a lamp
    flat: bool = False  # lies on the floor (rug): no obstacle

    def moved(self, yaw: float, offset) -> SceneObject:
        c, s = np.cos(yaw), np.sin(yaw)
        light = None
        if self.light is not None:
            light = np.array([c * self.light[0] - s * self.light[1],
                              s * self.light[0] + c * self.light[1], self.light[2]]) + offset
        return SceneObject(self.category, [Part(p.shape.moved(yaw, offset), p.family, p.group)
                                           for p in self.parts],
                           self.style_key, self.annotated, light, self.flat)

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        v = np.concatenate([p.shape.vertices for p in self.parts])
        return v.min(0), v.max(0)


@dataclass
class Room:
    size: np.ndarray  # (W, D, H) metres
    scene_type: str
    objects: list[SceneObject]
    main_light: np.ndarray  # position of the ceiling light
    windows: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # centre, normal
    # footprints (x0, y0, x1, y1) of everything reaching below 1.9 m: the camera keeps clear
    obstacles: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))

    def category_counts(self) -> dict[str, int]:
        out: dict[str, int] = {}
        for o in self.objects:
            out[o.category] = out.get(o.category, 0) + 1
        return out


def _u(rng, lo, hi) -> float:
    return float(rng.uniform(lo, hi))


PartSpec = tuple[Shape, str] | tuple[Shape, str, str]  # a Part's (shape, family[, group])


def _obj(category, parts, **kw) -> SceneObject:
    return SceneObject(category, [Part(*p) if isinstance(p, tuple) else p for p in parts], **kw)


# -- furniture builders (local frame) --------------------------------------------------------

def _legs(w, d, h, size, inset, family, round_legs=False, z=0.0):
    out = []
    for sx in (-1, 1):
        for sy in (-1, 1):
            x, y = sx * (w / 2 - inset), sy * (d / 2 - inset)
            shape = (cylinder(size / 2, h, (x, y, z), segments=8) if round_legs
                     else box_on((size, size, h), x, y, z))
            out.append((shape, family))
    return out


def book_row(rng, x0, x1, y, z, max_h, depth_max, standing=True) -> SceneObject | None:
    """Books standing side by side from ``x0`` towards ``x1`` on a surface at height ``z``."""
    parts, x, i = [], x0 + _u(rng, 0, 0.08), 0
    fill_to = x0 + (x1 - x0) * _u(rng, 0.4, 1.0)
    while x < fill_to:
        bw = _u(rng, 0.015, 0.05)
        if x + bw > x1:
            break
        bh = min(max_h, _u(rng, 0.16, 0.3))
        bd = min(depth_max, _u(rng, 0.13, 0.24))
        parts.append(Part(box_on((bw, bd, bh), x + bw / 2, y, z), "book", f"b{i}"))
        x += bw + (0.0 if rng.random() < 0.85 else _u(rng, 0.02, 0.1))
        i += 1
    return _obj("book", parts) if parts else None


def book_stack(rng, x, y, z, n=None) -> SceneObject:
    """1-4 books lying on each other, each turned a little."""
    parts = []
    for i in range(int(n or rng.integers(1, 5))):
        bw, bd, bh = _u(rng, 0.15, 0.24), _u(rng, 0.2, 0.3), _u(rng, 0.015, 0.045)
        book = box_on((bw, bd, bh)).moved(_u(rng, -0.3, 0.3), (x + _u(rng, -0.02, 0.02), y, z))
        parts.append(Part(book, "book", f"b{i}"))
        z += bh
    return _obj("book", parts)


def cup(rng, x, y, z) -> SceneObject:
    r, h = _u(rng, 0.035, 0.045), _u(rng, 0.08, 0.12)
    return _obj("cup", [(cylinder(r, h, (x, y, z), segments=12), "ceramic")],
                annotated=rng.random() > 0.1)


def plant(rng, x, y, z, size=1.0) -> SceneObject:
    pr, ph = 0.1 * size * _u(rng, 0.8, 1.3), 0.2 * size * _u(rng, 0.8, 1.3)
    fh = ph * _u(rng, 1.5, 3.0)
    parts = [(frustum(pr * 0.75, pr, ph, (x, y, z), segments=12), "pot"),
             (frustum(pr * 1.6, pr * 0.3, fh, (x, y, z + ph), segments=10), "leaves")]
    return _obj("plant", parts, annotated=rng.random() > 0.1)


def storage_box(rng, x, y, z, size=None) -> SceneObject:
    w, d, h = size or (_u(rng, 0.3, 0.6), _u(rng, 0.25, 0.45), _u(rng, 0.2, 0.45))
    plastic = rng.random() < 0.3
    return _obj("storage bin" if plastic else "box",
                [(box_on((w, d, h), x, y, z), "plastic" if plastic else "cardboard")],
                annotated=rng.random() > 0.08)


def table_lamp(rng, x=0.0, y=0.0, z=0.0) -> SceneObject:
    stem = _u(rng, 0.22, 0.35)
    rb, rt, sh = _u(rng, 0.12, 0.17), _u(rng, 0.07, 0.11), _u(rng, 0.16, 0.22)
    base = rng.choice(["metal", "ceramic"])
    parts = [(cylinder(_u(rng, 0.06, 0.08), 0.025, (x, y, z)), base),
             (cylinder(0.012, stem, (x, y, z + 0.025), segments=8), "metal"),
             (frustum(rb, rt, sh, (x, y, z + stem - 0.04)), "lampshade")]
    return _obj("lamp", parts, light=np.array([x, y, z + stem + sh / 2 - 0.04]))


def floor_lamp(rng) -> SceneObject:
    pole = _u(rng, 1.3, 1.55)
    rb, rt, sh = _u(rng, 0.18, 0.24), _u(rng, 0.12, 0.16), _u(rng, 0.24, 0.32)
    parts = [(cylinder(_u(rng, 0.13, 0.16), 0.03), "metal"),
             (cylinder(0.015, pole, (0, 0, 0.03), segments=8), "metal"),
             (frustum(rb, rt, sh, (0, 0, pole - 0.05)), "lampshade")]
    return _obj("lamp", parts, light=np.array([0.0, 0.0, pole + sh / 2 - 0.05]))


def chair(rng, family=None) -> SceneObject:
    sw, sd, sz = _u(rng, 0.4, 0.46), _u(rng, 0.4, 0.46), _u(rng, 0.43, 0.47)
    fam = family or ("wood" if rng.random() < 0.5 else "plastic")
    leg = "wood" if fam == "wood" else rng.choice(["metal", "plastic"])
    parts = [(box_on((sw, sd, 0.04), 0, 0, sz - 0.04), fam)]
    parts += _legs(sw, sd, sz - 0.04, 0.035, 0.02, leg, round_legs=leg == "metal")
    for sx in (-1, 1):
        parts.append((box_on((0.035, 0.035, 0.45), sx * (sw / 2 - 0.02), -sd / 2 + 0.02, sz), leg))
    parts.append((box_on((sw, 0.025, _u(rng, 0.15, 0.28)), 0, -sd / 2 + 0.02, sz + 0.2), fam))
    return _obj("chair", parts)


def office_chair(rng) -> SceneObject:
    parts = [(box_on((0.48, 0.46, 0.08), 0, 0.02, 0.44), "upholstery"),
             (box_on((0.44, 0.06, _u(rng, 0.4, 0.55)), 0, -0.21, 0.58), "upholstery"),
             (box_on((0.05, 0.03, 0.2), 0, -0.2, 0.44), "metal"),
             (cylinder(0.025, 0.36, (0, 0, 0.08), segments=10), "metal")]
    for k in range(5):
        parts.append((box((0.3, 0.05, 0.04), (0.15, 0, 0.07)).moved(k * 2 * np.pi / 5 + 0.3),
                      "metal"))
    if rng.random() < 0.6:
        for sx in (-1, 1):
            parts.append((box_on((0.05, 0.26, 0.03), sx * 0.26, 0.0, 0.66), "plastic"))
            parts.append((box_on((0.03, 0.03, 0.14), sx * 0.26, -0.06, 0.52), "metal"))
    return _obj("office chair", parts)


def armchair(rng) -> SceneObject:
    w, d = _u(rng, 0.75, 0.9), _u(rng, 0.75, 0.9)
    f = "sofa_fabric"
    parts = [(box_on((w, d, 0.34), 0, 0, 0.08), f),
             (box_on((w, 0.18, 0.78), 0, -d / 2 + 0.09, 0.08), f),
             (box_on((0.16, d, 0.56), -(w / 2 - 0.08), 0, 0.08), f),
             (box_on((0.16, d, 0.56), w / 2 - 0.08, 0, 0.08), f),
             (box_on((w - 0.32, d - 0.2, 0.1), 0, 0.09, 0.42), f)]
    parts += _legs(w, d, 0.08, 0.05, 0.05, "wood")
    return _obj("armchair", parts)


def bed_group(rng) -> list[SceneObject]:
    w = float(rng.choice([0.9, 1.4, 1.6, 1.8])) + _u(rng, -0.02, 0.02)
    length, base, mat = _u(rng, 1.95, 2.1), _u(rng, 0.25, 0.35), _u(rng, 0.18, 0.25)
    frame = "wood" if rng.random() < 0.6 else "sofa_fabric"
    top = base + mat
    duvet = length * _u(rng, 0.55, 0.7)
    yd = length / 2 - duvet / 2 + 0.02
    parts = [(box_on((w, length, base), 0, 0, 0), frame),
             (box_on((w + 0.06, 0.06, _u(rng, 0.8, 1.15)), 0, -length / 2 - 0.03, 0), frame),
             (box_on((w - 0.04, length - 0.06, mat), 0, 0.0, base), "bedding", "sheet"),
             (box_on((w + 0.04, duvet, 0.05), 0, yd, top - 0.02), "bedding", "duvet"),
             (box_on((0.02, duvet, mat + 0.05), -(w / 2 + 0.01), yd, base), "bedding", "duvet"),
             (box_on((0.02, duvet, mat + 0.05), w / 2 + 0.01, yd, base), "bedding", "duvet")]
    objs = [_obj("bed", parts)]
    n_pillows = 1 if w < 1.2 else 2
    pw = min(0.62, (w - 0.1) / n_pillows - 0.04)
    for i in range(n_pillows):
        x = (i - (n_pillows - 1) / 2) * (pw + 0.04)
        p = box_on((pw, _u(rng, 0.33, 0.4), _u(rng, 0.1, 0.15)), 0, 0, 0)
        p = p.moved(_u(rng, -0.08, 0.08), (x, -length / 2 + 0.26, top))
        objs.append(_obj("pillow", [(p, "pillow")], style_key="pillows"))
    for side in (-1, 1):  # night stands with lamps
        if rng.random() < (0.85 if w > 1.2 else 0.5):
            ns = nightstand_group(rng)
            dx = side * (w / 2 + 0.04 + 0.28)
            objs += [o.moved(0, (dx, -length / 2 + 0.22, 0)) for o in ns]
    return objs


def nightstand_group(rng) -> list[SceneObject]:
    w, d, h = _u(rng, 0.4, 0.52), _u(rng, 0.35, 0.42), _u(rng, 0.45, 0.62)
    parts = [(box_on((w, d, h), 0, 0, 0), "wood"),
             (box_on((w - 0.04, 0.012, h * 0.3), 0, d / 2 + 0.006, h * 0.6), "wood", "front"),
             (box_on((0.1, 0.02, 0.015), 0, d / 2 + 0.02, h * 0.75), "metal")]
    objs = [_obj("nightstand", parts, style_key="nightstands")]
    if rng.random() < 0.75:
        objs.append(table_lamp(rng, _u(rng, -0.04, 0.04), -0.03, h))
    elif rng.random() < 0.5:
        objs.append(book_stack(rng, 0, 0, h))
    return objs


def desk_group(rng, office: bool) -> list[SceneObject]:
    w, d, h = _u(rng, 1.0, 1.6), _u(rng, 0.6, 0.75), _u(rng, 0.72, 0.76)
    parts: list[PartSpec] = [(box_on((w, d, 0.03), 0, 0, h - 0.03), "wood")]
    if rng.random() < 0.5:
        parts += _legs(w, d, h - 0.03, 0.04, 0.03, "metal")
    else:
        for sx in (-1, 1):
            parts.append((box_on((0.03, d, h - 0.03), sx * (w / 2 - 0.015), 0, 0), "wood"))
        parts.append((box_on((w - 0.06, 0.02, 0.4), 0, -d / 2 + 0.05, h - 0.43), "wood"))
    if rng.random() < 0.4:
        parts.append((box_on((0.4, d - 0.06, h - 0.05), w / 2 - 0.23, 0, 0), "wood", "drawers"))
    objs = [_obj("desk", parts)]
    free = [-w / 2 + 0.12, w / 2 - 0.12]  # x range still free on the desk top
    if rng.random() < (0.9 if office else 0.4):
        mw, mh = _u(rng, 0.48, 0.65), _u(rng, 0.28, 0.36)
        x = _u(rng, -0.15, 0.15)
        objs.append(_obj("monitor", [
            (box_on((mw, 0.03, mh), x, -d / 2 + 0.2, h + 0.11), "screen"),
            (box_on((0.05, 0.03, 0.13), x, -d / 2 + 0.17, h), "plastic"),
            (box_on((0.22, 0.16, 0.015), x, -d / 2 + 0.2, h), "plastic")]))
    if rng.random() < 0.6:
        objs.append(book_stack(rng, free[0] + 0.05, _u(rng, -0.1, 0.1), h))
    if rng.random() < 0.4:
        objs.append(cup(rng, free[1] - _u(rng, 0, 0.15), _u(rng, 0.0, 0.2), h))
    if rng.random() < 0.3:
        objs.append(table_lamp(rng, free[1] - 0.05, -d / 2 + 0.15, h))
    c = office_chair(rng) if office else chair(rng)
    objs.append(c.moved(np.pi + _u(rng, -0.35, 0.35), (_u(rng, -0.2, 0.2), d / 2 + 0.12, 0)))
    return objs


def sofa_group(rng) -> list[SceneObject]:
    w, d = _u(rng, 1.6, 2.4), _u(rng, 0.85, 0.95)
    f = "sofa_fabric"
    arm = _u(rng, 0.15, 0.22)
    n_seats = 2 if w < 2.0 else 3
    seat_w = (w - 2 * arm) / n_seats
    parts = [(box_on((w, d, 0.32), 0, 0, 0.08), f),
             (box_on((w, 0.2, 0.78), 0, -d / 2 + 0.1, 0.08), f),
             (box_on((arm, d, 0.54), -(w - arm) / 2, 0, 0.08), f),
             (box_on((arm, d, 0.54), (w - arm) / 2, 0, 0.08), f)]
    for i in range(n_seats):
        x = -w / 2 + arm + seat_w * (i + 0.5)
        parts.append((box_on((seat_w - 0.012, d - 0.22, 0.12), x, 0.1, 0.4), f))
    parts += _legs(w, d, 0.08, 0.05, 0.06, "wood")
    objs = [_obj("couch", parts)]
    for i in range(int(rng.integers(1, n_seats + 1))):
        x = -w / 2 + arm + seat_w * (i + 0.5) + _u(rng, -0.1, 0.1)
        c = box_on((_u(rng, 0.36, 0.45), 0.14, _u(rng, 0.36, 0.44)), 0, 0, 0)
        objs.append(_obj("cushion", [(c.moved(_u(rng, -0.15, 0.15), (x, -d / 2 + 0.28, 0.52)),
                                      "pillow")], style_key="cushions"))
    if rng.random() < 0.7:
        ct = coffee_table_group(rng)
        gap = _u(rng, 0.35, 0.45)
        ct_d = max(o.bounds()[1][1] for o in ct) * 2
        objs += [o.moved(0, (0, d / 2 + gap + ct_d / 2, 0)) for o in ct]
        if rng.random() < 0.6:
            rw, rd = min(w + 0.2, _u(rng, 1.4, 2.2)), _u(rng, 1.0, 1.5)
            objs.append(_obj("rug", [(box_on((rw, rd, 0.01), 0, d / 2 + gap + ct_d / 2, 0),
                                      "rug")], flat=True))
    if rng.random() < 0.4:
        objs.append(floor_lamp(rng).moved(0, (w / 2 + 0.3, -d / 2 + 0.3, 0)))
    return objs


def coffee_table_group(rng) -> list[SceneObject]:
    w, d, h = _u(rng, 0.9, 1.2), _u(rng, 0.5, 0.65), _u(rng, 0.38, 0.45)
    parts = [(box_on((w, d, 0.04), 0, 0, h - 0.04), "wood")]
    parts += _legs(w, d, h - 0.04, 0.05, 0.05, "wood")
    if rng.random() < 0.5:
        parts.append((box_on((w - 0.1, d - 0.1, 0.02), 0, 0, 0.1), "wood"))
    objs = [_obj("coffee table", parts)]
    if rng.random() < 0.6:
        objs.append(book_stack(rng, _u(rng, -w / 4, 0), _u(rng, -0.08, 0.08), h))
    if rng.random() < 0.5:
        objs.append(cup(rng, _u(rng, 0.1, w / 2 - 0.1), _u(rng, -0.1, 0.1), h))
    return objs


def cabinet_group(rng, tall: bool, category="cabinet", items=True) -> list[SceneObject]:
    w, d = _u(rng, 0.6, 1.2), _u(rng, 0.4, 0.58)
    h = _u(rng, 1.6, 2.1) if tall else _u(rng, 0.7, 1.0)
    fam = "wood" if rng.random() < 0.5 else "cabinet_paint"
    doors = 1 if w < 0.7 else 2
    parts: list[PartSpec] = [(box_on((w, d, h), 0, 0, 0), fam)]
    dw = w / doors
    for i in range(doors):
        x = -w / 2 + dw * (i + 0.5)
        parts.append((box_on((dw - 0.008, 0.015, h - 0.04), x, d / 2 + 0.0075, 0.02), fam, "door"))
        hx = x + (dw / 2 - 0.05) * (1 if i == 0 and doors == 2 else -1)
        parts.append((box_on((0.02, 0.02, 0.12), hx, d / 2 + 0.02, h * 0.55), "metal"))
    objs = [_obj(category, parts)]
    if items and not tall:
        objs += surface_items(rng, w, d, h)
    elif items and rng.random() < 0.4:
        objs.append(storage_box(rng, 0, 0, h, (min(w - 0.1, 0.5), d - 0.1, _u(rng, 0.2, 0.35))))
    return objs


def dresser_group(rng) -> list[SceneObject]:
    w, d, h = _u(rng, 0.8, 1.4), _u(rng, 0.45, 0.55), _u(rng, 0.75, 1.1)
    rows = int(rng.integers(3, 5))
    parts: list[PartSpec] = [(box_on((w, d, h), 0, 0, 0), "wood")]
    rh = (h - 0.08) / rows
    for r in range(rows):
        z = 0.06 + r * rh
        parts.append((box_on((w - 0.04, 0.015, rh - 0.015), 0, d / 2 + 0.0075, z), "wood", "front"))
        for hx in (-w / 4, w / 4):
            parts.append((box_on((0.1, 0.02, 0.015), hx, d / 2 + 0.02, z + rh / 2), "metal"))
    return [_obj("dresser", parts)] + surface_items(rng, w, d, h)


def surface_items(rng, w, d, h) -> list[SceneObject]:
    """A few props on a top surface of width ``w``, depth ``d`` at height ``h``."""
    objs = []
    slots = np.linspace(-w / 2 + 0.15, w / 2 - 0.15, 3)
    for x in slots:
        r = rng.random()
        if r < 0.2:
            objs.append(table_lamp(rng, x, 0, h))
        elif r < 0.4:
            objs.append(book_stack(rng, x, 0, h))
        elif r < 0.55:
            objs.append(plant(rng, x, 0, h, size=0.7))
        elif r < 0.7:
            objs.append(storage_box(rng, x, 0, h, (_u(rng, 0.15, 0.25), _u(rng, 0.15, 0.25),
                                                   _u(rng, 0.1, 0.25))))
        elif r < 0.8:
            objs.append(cup(rng, x, _u(rng, -0.1, 0.1), h))
    return objs


def bookshelf_group(rng) -> list[SceneObject]:
    w, d, h, t = _u(rng, 0.6, 1.2), _u(rng, 0.28, 0.38), _u(rng, 1.2, 2.0), 0.02
    fam = "wood" if rng.random() < 0.7 else "cabinet_paint"
    parts = [(box_on((t, d, h), -(w - t) / 2, 0, 0), fam),
             (box_on((t, d, h), (w - t) / 2, 0, 0), fam),
             (box_on((w, d, t), 0, 0, h - t), fam),
             (box_on((w - 2 * t, d, 0.06), 0, 0, 0), fam),
             (box_on((w - 2 * t, 0.01, h - t), 0, -d / 2 + 0.005, 0), fam, "back")]
    n = max(2, int((h - 0.1) / 0.33))
    levels = np.linspace(0.06, h - t, n + 1)
    for z in levels[1:-1]:
        parts.append((box_on((w - 2 * t, d - 0.01, t), 0, 0.005, z - t), fam))
    objs = [_obj("bookshelf", parts)]
    for z0, z1 in zip(levels[:-1], levels[1:], strict=True):
        if rng.random() < 0.15:
            objs.append(storage_box(rng, _u(rng, -0.1, 0.1), 0.01, z0,
                                    (min(0.35, w - 0.1), d - 0.06, min(0.22, z1 - z0 - 0.05))))
        elif rng.random() < 0.9:
            row = book_row(rng, -w / 2 + t, w / 2 - t, 0.0, z0, z1 - z0 - t - 0.02, d - 0.04)
            if row:
                objs.append(row)
    return objs


def counter_group(rng, length: float, upper: bool) -> list[SceneObject]:
    units = max(2, round(length / 0.6))
    uw = length / units
    fam = "wood" if rng.random() < 0.4 else "cabinet_paint"
    base: list[PartSpec] = []
    upper_parts: list[PartSpec] = []
    for i in range(units):
        x = -length / 2 + uw * (i + 0.5)
        base.append((box_on((uw - 0.004, 0.56, 0.8), x, -0.03, 0.06), fam))
        base.append((box_on((uw - 0.01, 0.015, 0.72), x, 0.255, 0.1), fam, "door"))
        base.append((box_on((0.12, 0.02, 0.02), x, 0.27, 0.74), "metal"))
        if upper:
            upper_parts.append((box_on((uw - 0.004, 0.34, 0.7), x, -0.31 + 0.17, 1.45), fam))
            upper_parts.append((box_on((uw - 0.01, 0.015, 0.66), x, -0.31 + 0.3475, 1.47), fam,
                                "door"))
    base.append((box_on((length, 0.5, 0.06), 0, -0.06, 0), "metal"))  # plinth
    objs = [_obj("kitchen cabinet", base, style_key="kitchen"),
            _obj("counter", [(box_on((length, 0.62, 0.04), 0, 0.0, 0.86), "countertop")])]
    if upper_parts:
        objs.append(_obj("kitchen cabinet", upper_parts, style_key="kitchen"))
    objs += surface_items(rng, length, 0.6, 0.9)
    return objs


def dining_group(rng) -> list[SceneObject]:
    w, d, h = _u(rng, 1.2, 1.8), _u(rng, 0.8, 1.0), _u(rng, 0.73, 0.76)
    parts = [(box_on((w, d, 0.035), 0, 0, h - 0.035), "wood")]
    parts += _legs(w, d, h - 0.035, 0.06, 0.06, "wood", round_legs=rng.random() < 0.3)
    objs = [_obj("dining table" if rng.random() < 0.5 else "table", parts)]
    per_side = 1 if w < 1.4 else 2
    fam = "wood" if rng.random() < 0.5 else "plastic"
    xs = [0.0] if per_side == 1 else [-w / 4, w / 4]
    spots = [(x, -(d / 2 + 0.2), 0.0) for x in xs] + [(x, d / 2 + 0.2, np.pi) for x in xs]
    if rng.random() < 0.4:
        spots += [(-(w / 2 + 0.2), 0.0, -np.pi / 2), (w / 2 + 0.2, 0.0, np.pi / 2)]
    for x, y, yaw in spots:
        if rng.random() < 0.85:
            c = chair(rng, fam)
            c.style_key = "dining chairs"
            objs.append(c.moved(yaw + _u(rng, -0.2, 0.2), (x + _u(rng, -0.05, 0.05),
                                                           y + np.sign(y) * _u(rng, 0, 0.1), 0)))
    for x in rng.uniform(-w / 2 + 0.15, w / 2 - 0.15, int(rng.integers(0, 3))):
        objs.append(cup(rng, float(x), _u(rng, -d / 4, d / 4), h))
    if rng.random() < 0.4:
        objs.append(plant(rng, 0, 0, h, size=0.6))
    return objs


# -- wall items (local frame: on the wall plane y = back, bottom at z = 0) -------------------

def picture(rng) -> SceneObject:
    w, h = _u(rng, 0.3, 1.0), _u(rng, 0.3, 0.8)
    if rng.random() < 0.3:
        return _obj("poster", [(box_on((w, 0.004, h), 0, 0, 0), "art")])
    return _obj("picture", [(box_on((w, 0.025, h), 0, 0, 0), "frame"),
                            (box_on((w - 0.06, 0.006, h - 0.06), 0, 0.0155, 0.03), "art")])


def wall_tv(rng) -> SceneObject:
    w = _u(rng, 0.8, 1.3)
    return _obj("tv", [(box_on((w, 0.06, w * 0.58), 0, 0, 0), "screen")])


def whiteboard(rng) -> SceneObject:
    w, h = _u(rng, 1.2, 1.8), _u(rng, 0.9, 1.2)
    return _obj("whiteboard", [(box_on((w, 0.015, h), 0, 0, 0), "whiteboard"),
                               (box_on((w, 0.03, 0.03), 0, 0.01, -0.03), "metal")])


def wall_shelf(rng) -> list[SceneObject]:
    w, d = _u(rng, 0.6, 1.0), _u(rng, 0.2, 0.25)
    objs = [_obj("shelf", [(box_on((w, d, 0.025), 0, 0, 0), "wood")])]
    r = rng.random()
    if r < 0.6:
        row = book_row(rng, -w / 2, w / 2, 0.0, 0.025, 0.28, d - 0.02)
        if row:
            objs.append(row)
    elif r < 0.8:
        objs.append(plant(rng, 0, 0, 0.025, size=0.6))
    else:
        objs.append(storage_box(rng, 0, 0, 0.025, (0.3, d - 0.04, 0.2)))
    return objs


# -- planning --------------------------------------------------------------------------------

@dataclass
class _Wall:
    start: np.ndarray  # corner where the wall coordinate s = 0
    tangent: np.ndarray
    normal: np.ndarray  # into the room
    length: float
    yaw: float  # rotation that turns a local frame's +y into ``normal``


class _Planner:
    """Free-space bookkeeping: floor footprints and occupied rectangles on each wall."""

    def __init__(self, rng, size):
        self.rng = rng
        self.W, self.D, self.H = size
        W, D = self.W, self.D
        self.walls = [
            _Wall(np.array([0.0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), W, 0.0),
            _Wall(np.array([W, 0.0]), np.array([0.0, 1.0]), np.array([-1.0, 0.0]), D, np.pi / 2),
            _Wall(np.array([W, D]), np.array([-1.0, 0.0]), np.array([0.0, -1.0]), W, np.pi),
            _Wall(np.array([0.0, D]), np.array([0.0, -1.0]), np.array([1.0, 0.0]), D, -np.pi / 2),
        ]
        self.floor: list[np.ndarray] = []  # x0 y0 x1 y1 z_top
        self.on_wall: list[list[tuple[float, float, float, float]]] = [[] for _ in range(4)]
        self.objects: list[SceneObject] = []

    def _wall_free(self, k, s0, s1, z0, z1, margin=0.05) -> bool:
        if s0 < 0.02 or s1 > self.walls[k].length - 0.02:
            return False
        for a0, a1, b0, b1 in self.on_wall[k]:
            if s0 < a1 + margin and a0 < s1 + margin and z0 < b1 + margin and b0 < z1 + margin:
                return False
        return True

    def _floor_free(self, rect, clearance=0.04) -> bool:
        x0, y0, x1, y1 = rect
        if x0 < -1e-6 or y0 < -1e-6 or x1 > self.W + 1e-6 or y1 > self.D + 1e-6:
            return False
        for r in self.floor:
            if (x0 < r[2] + clearance and r[0] < x1 + clearance
                    and y0 < r[3] + clearance and r[1] < y1 + clearance):
                return False
        return True

    def reserve_floor(self, rect, top=3.0):
        self.floor.append(np.array([*rect, top]))

    def _commit(self, objs: list[SceneObject]):
        for o in objs:
            lo, hi = o.bounds()
            if lo[2] < 0.05 and not o.flat:
                self.reserve_floor((lo[0], lo[1], hi[0], hi[1]), hi[2])
        self.objects += objs

    def _footprints(self, objs):
        out = []
        for o in objs:
            lo, hi = o.bounds()
            if lo[2] < 0.05 and not o.flat:
                out.append((lo[0], lo[1], hi[0], hi[1]))
        return out

    def place_on_wall_floor(self, group: list[SceneObject], tries=40, walls=None) -> bool:
        """Place a floor-standing group with its back against a wall (1 cm gap)."""
        lo = np.min([o.bounds()[0] for o in group], 0)
        hi = np.max([o.bounds()[1] for o in group], 0)
        width = hi[0] - lo[0]
        for _ in range(tries):
            k = int(self.rng.choice(walls if walls is not None else 4))
            wall = self.walls[k]
            if wall.length < width + 0.1:
                continue
            s = self.rng.uniform(width / 2 + 0.02, wall.length - width / 2 - 0.02)
            s0, s1 = s - width / 2, s + width / 2
            if not self._wall_free(k, s0, s1, 0.0, hi[2]):
                continue
            # local x = tangent, local y = normal; the group's back (lo y) touches the wall
            centre = wall.start + wall.tangent * (s - (lo[0] + hi[0]) / 2) + wall.normal * (
                0.01 - lo[1])
            placed = [o.moved(wall.yaw, (centre[0], centre[1], 0.0)) for o in group]
            if all(self._floor_free(r) for r in self._footprints(placed)):
                self._commit(placed)
                return True
        return False

    def place_free(self, group: list[SceneObject], tries=40, margin=0.5) -> bool:
        """Place a group anywhere on the floor (tables in the middle), random 90° turn."""
        for _ in range(tries):
            yaw = float(self.rng.integers(4)) * np.pi / 2 + self.rng.uniform(-0.1, 0.1)
            x = self.rng.uniform(margin, self.W - margin)
            y = self.rng.uniform(margin, self.D - margin)
            placed = [o.moved(yaw, (x, y, 0.0)) for o in group]
            if all(self._floor_free(r, 0.15) for r in self._footprints(placed)):
                self._commit(placed)
                return True
        return False

    def _wall_items_below(self, k, s0, s1) -> float:
        """Top height of floor furniture standing against wall ``k`` within [s0, s1]."""
        wall, top = self.walls[k], 0.0
        for r in self.floor:
            corners = np.array([[r[0], r[1]], [r[2], r[3]]])
            rel = corners - wall.start
            s = rel @ wall.tangent
            dist = rel @ wall.normal
            if dist.min() < 0.8 and s.min() < s1 and s.max() > s0:
                top = max(top, r[4])
        return top

    def place_on_wall(self, group: list[SceneObject], z_range, tries=40, walls=None,
                      above_furniture=0.15) -> bool:
        """Hang a group (local back at its min y) on free wall space, bottom in ``z_range``."""
        lo = np.min([o.bounds()[0] for o in group], 0)
        hi = np.max([o.bounds()[1] for o in group], 0)
        width, height = hi[0] - lo[0], hi[2] - lo[2]
        for _ in range(tries):
            k = int(self.rng.choice(walls if walls is not None else 4))
            wall = self.walls[k]
            if wall.length < width + 0.3:
                continue
            s = self.rng.uniform(width / 2 + 0.1, wall.length - width / 2 - 0.1)
            z = self.rng.uniform(*z_range)
            s0, s1 = s - width / 2, s + width / 2
            if z + height > self.H - 0.1 or not self._wall_free(k, s0, s1, z, z + height):
                continue
            if self._wall_items_below(k, s0, s1) > z - above_furniture:
                continue
            centre = wall.start + wall.tangent * (s - (lo[0] + hi[0]) / 2) + wall.normal * (
                0.002 - lo[1])
            self.objects += [o.moved(wall.yaw, (centre[0], centre[1], z - lo[2])) for o in group]
            self.on_wall[k].append((s0, s1, z, z + height))
            return True
        return False


def _shell(planner: _Planner, rng) -> list[tuple[np.ndarray, np.ndarray]]:
    """Floor, ceiling, walls, the door and the windows (with curtains and radiators)."""
    W, D, H = planner.W, planner.D, planner.H
    t = 0.1
    planner.objects += [
        _obj("floor", [(box((W + 2 * t, D + 2 * t, t), (W / 2, D / 2, -t / 2)), "floor")]),
        _obj("ceiling", [(box((W + 2 * t, D + 2 * t, t), (W / 2, D / 2, H + t / 2)), "ceiling")]),
    ]
    walls = [box((W + 2 * t, t, H), (W / 2, -t / 2, H / 2)),
             box((t, D + 2 * t, H), (W + t / 2, D / 2, H / 2)),
             box((W + 2 * t, t, H), (W / 2, D + t / 2, H / 2)),
             box((t, D + 2 * t, H), (-t / 2, D / 2, H / 2))]
    planner.objects += [_obj("wall", [(w, "wall")], style_key="walls") for w in walls]

    # door: leaf, frame and handle, with its swing area kept free
    door_wall = int(rng.integers(4))
    wall = planner.walls[door_wall]
    dw, dh = _u(rng, 0.8, 0.92), _u(rng, 2.0, 2.12)
    s = _u(rng, dw / 2 + 0.15, wall.length - dw / 2 - 0.15)
    parts = [(box_on((dw, 0.04, dh), 0, 0.02, 0), "door"),
             (box_on((0.06, 0.05, dh + 0.06), -(dw / 2 + 0.03), 0.025, 0), "door", "frame"),
             (box_on((0.06, 0.05, dh + 0.06), dw / 2 + 0.03, 0.025, 0), "door", "frame"),
             (box_on((dw + 0.12, 0.05, 0.06), 0, 0.025, dh), "door", "frame"),
             (box_on((0.12, 0.05, 0.025), dw / 2 - 0.1, 0.065, 1.0), "metal")]
    xy = wall.start + wall.tangent * s
    planner.objects.append(_obj("door", parts).moved(wall.yaw, (xy[0], xy[1], 0.0)))
    planner.on_wall[door_wall].append((s - dw / 2 - 0.1, s + dw / 2 + 0.1, 0.0, dh + 0.1))
    a = xy + wall.tangent * (dw / 2 + 0.05)
    b = xy - wall.tangent * (dw / 2 + 0.05) + wall.normal * 0.95
    # top 0: the swing area stays clear of furniture but is free space for the camera
    planner.reserve_floor((min(a[0], b[0]), min(a[1], b[1]), max(a[0], b[0]), max(a[1], b[1])),
                          top=0.0)

    windows: list[tuple[np.ndarray, np.ndarray]] = []
    n_windows = 1 if rng.random() < 0.65 else 2
    for _ in range(40):
        if len(windows) >= n_windows:
            break
        k = int(rng.integers(4))
        wall = planner.walls[k]
        ww = _u(rng, 0.8, 1.6)
        sill, top = _u(rng, 0.75, 1.0), min(H - 0.25, _u(rng, 2.0, 2.3))
        curtains = rng.random() < 0.6
        cw = _u(rng, 0.3, 0.5) if curtains else 0.0
        half = ww / 2 + cw + 0.05
        if wall.length < 2 * half + 0.4:
            continue
        s = _u(rng, half + 0.1, wall.length - half - 0.1)
        if not planner._wall_free(k, s - half, s + half, 0.0 if curtains else sill - 0.05, H):
            continue
        parts = [(box_on((ww, 0.02, top - sill), 0, 0.01, sill), "glass"),
                 (box_on((ww + 0.1, 0.06, 0.05), 0, 0.03, top), "frame"),
                 (box_on((ww + 0.1, 0.12, 0.04), 0, 0.06, sill - 0.04), "frame"),
                 (box_on((0.05, 0.06, top - sill), -(ww / 2 + 0.025), 0.03, sill), "frame"),
                 (box_on((0.05, 0.06, top - sill), ww / 2 + 0.025, 0.03, sill), "frame"),
                 (box_on((0.04, 0.05, top - sill), 0, 0.035, sill), "frame")]
        xy = wall.start + wall.tangent * s
        planner.objects.append(_obj("window", parts).moved(wall.yaw, (xy[0], xy[1], 0.0)))
        centre = np.array([xy[0], xy[1], (sill + top) / 2])
        windows.append((centre, np.array([*wall.normal, 0.0])))
        z0 = sill - 0.05
        if curtains:
            rod = min(H - 0.05, top + 0.15)
            length = rod - (0.02 if rng.random() < 0.7 else sill - 0.1)
            cparts = [(box_on((2 * half, 0.03, 0.03), 0, 0.12, rod), "metal")]
            for side in (-1, 1):
                folds = int(rng.integers(3, 7))
                sheet = folded_sheet(cw, length, 0.05, folds,
                                     (side * (ww / 2 + cw / 2 - 0.05), 0.12, rod - length / 2))
                cparts.append((sheet, "curtain"))
            planner.objects.append(_obj("curtain", cparts, style_key="curtains")
                                   .moved(wall.yaw, (xy[0], xy[1], 0.0)))
            z0 = rod - length - 0.05
            if rod - length < 0.3:
                planner.reserve_floor(_rect_along(wall, s - half, s + half, 0.0, 0.2))
        planner.on_wall[k].append((s - half, s + half, z0, H))
        if rng.random() < 0.35 and sill > 0.75:  # radiator below the window
            rw = min(ww, _u(rng, 0.7, 1.2))
            rad = _obj("radiator", [(box_on((rw, 0.1, 0.5), 0, 0.08, 0.15), "radiator"),
                                    (box_on((0.03, 0.04, 0.15), -rw / 3, 0.05, 0.0), "metal"),
                                    (box_on((0.03, 0.04, 0.15), rw / 3, 0.05, 0.0), "metal")])
            planner.objects.append(rad.moved(wall.yaw, (xy[0], xy[1], 0.0)))
            planner.reserve_floor(_rect_along(wall, s - rw / 2, s + rw / 2, 0.0, 0.15), 0.65)
    return windows


def _rect_along(wall: _Wall, s0, s1, d0, d1):
    pts = np.array([wall.start + wall.tangent * s + wall.normal * d
                    for s in (s0, s1) for d in (d0, d1)])
    lo, hi = pts.min(0), pts.max(0)
    return (lo[0], lo[1], hi[0], hi[1])


def _furnish(planner: _Planner, rng, scene_type: str):
    P = planner
    if scene_type == "bedroom":
        P.place_on_wall_floor(bed_group(rng))
        P.place_on_wall_floor(dresser_group(rng) if rng.random() < 0.6
                              else cabinet_group(rng, tall=True))
        if rng.random() < 0.5:
            P.place_on_wall_floor(desk_group(rng, office=False))
        if rng.random() < 0.3:
            P.place_on_wall_floor(bookshelf_group(rng))
        if rng.random() < 0.4:
            P.place_on_wall([wall_tv(rng)], (0.9, 1.3))
        if rng.random() < 0.5:
            P.place_free([_obj("rug", [(box_on((_u(rng, 1.0, 1.8), _u(rng, 0.7, 1.2), 0.01)),
                                        "rug")], flat=True)])
    elif scene_type == "living room":
        P.place_on_wall_floor(sofa_group(rng))
        if rng.random() < 0.6:  # tv on a low cabinet
            stand = cabinet_group(rng, tall=False, items=False)
            w = stand[0].bounds()[1][0] * 2
            h = stand[0].bounds()[1][2]
            tw = min(w + 0.3, _u(rng, 0.8, 1.3))
            stand.append(_obj("tv", [(box_on((tw, 0.05, tw * 0.58), 0, -0.05, h + 0.08), "screen"),
                                     (box_on((0.3, 0.2, 0.02), 0, 0.0, h), "plastic"),
                                     (box_on((0.06, 0.04, 0.08), 0, -0.05, h), "plastic")]))
            P.place_on_wall_floor(stand)
        else:
            P.place_on_wall([wall_tv(rng)], (0.9, 1.3))
        for _ in range(int(rng.integers(0, 3))):
            P.place_free([armchair(rng)], margin=0.6)
        for _ in range(int(rng.integers(1, 3))):
            P.place_on_wall_floor(bookshelf_group(rng))
        if rng.random() < 0.4:
            P.place_on_wall_floor([floor_lamp(rng)])
    elif scene_type == "office":
        for _ in range(int(rng.integers(1, 3))):
            P.place_on_wall_floor(desk_group(rng, office=True))
        for _ in range(int(rng.integers(1, 3))):
            P.place_on_wall_floor(bookshelf_group(rng))
        P.place_on_wall_floor(cabinet_group(rng, tall=rng.random() < 0.5))
        if rng.random() < 0.6:
            P.place_on_wall([whiteboard(rng)], (0.85, 1.1))
        for _ in range(int(rng.integers(1, 4))):
            P.place_on_wall_floor([storage_box(rng, 0, 0, 0)])
    else:  # kitchen with a dining table
        longest = int(np.argmax([w.length for w in P.walls]))
        length = min(P.walls[longest].length - 0.8, _u(rng, 1.8, 3.0))
        if not P.place_on_wall_floor(counter_group(rng, length, upper=True), walls=[longest]):
            P.place_on_wall_floor(counter_group(rng, min(length, 1.8), upper=False))
        P.place_free(dining_group(rng), margin=1.0)
        P.place_on_wall_floor(cabinet_group(rng, tall=rng.random() < 0.5, category="cabinet"))
        if rng.random() < 0.5:
            P.place_on_wall_floor(bookshelf_group(rng))
    # extras in every room
    if rng.random() < 0.6:
        P.place_on_wall_floor([plant(rng, 0, 0, 0, size=_u(rng, 1.2, 2.0))])
    for _ in range(int(rng.integers(0, 3))):
        P.place_on_wall_floor([storage_box(rng, 0, 0, 0)])
    if rng.random() < 0.4:
        P.place_on_wall_floor([chair(rng)])
    if rng.random() < 0.5:
        P.place_on_wall(wall_shelf(rng), (1.2, 1.6))
    for _ in range(int(rng.integers(1, 4))):
        P.place_on_wall([picture(rng)], (1.1, 1.6))
    for _ in range(int(rng.integers(2, 5))):
        P.place_on_wall([_obj("power outlet", [(box_on((0.08, 0.012, 0.08)), "white_plastic")])],
                        (0.25, 0.35), above_furniture=-1.0)


def add_clutter(planner: _Planner, rng, items: int) -> None:
    """``items`` extra boxes, chairs and plants standing free on the floor (the clutter shift
    factor): they occlude furniture. Drawn from their own ``rng``, after the room is complete,
    so the rest of the room does not change with the factor."""
    planner.rng = rng
    makers = (lambda: [storage_box(rng, 0, 0, 0)], lambda: [chair(rng)],
              lambda: [plant(rng, 0, 0, 0, size=_u(rng, 0.8, 1.6))])
    for _ in range(items):
        planner.place_free(makers[int(rng.integers(len(makers)))](), margin=0.35)


def build_room(rng: np.random.Generator, scene_type: str | None = None, clutter: int = 0,
               clutter_rng: np.random.Generator | None = None) -> Room:
    """A furnished room drawn from ``rng`` (its type too, unless given), with ``clutter``
    extra floor objects drawn from ``clutter_rng``."""
    size = np.array([_u(rng, *ROOM_WIDTH), _u(rng, *ROOM_DEPTH), _u(rng, *ROOM_HEIGHT)])
    scene_type = scene_type or str(rng.choice(SCENE_TYPES))
    planner = _Planner(rng, size)
    windows = _shell(planner, rng)
    _furnish(planner, rng, scene_type)
    W, D, H = size
    lx, ly = W / 2 + _u(rng, -0.4, 0.4), D / 2 + _u(rng, -0.4, 0.4)
    lamp_h = _u(rng, 0.05, 0.1)
    planner.objects.append(_obj("ceiling light", [
        (frustum(0.12, _u(rng, 0.18, 0.25), lamp_h, (lx, ly, H - lamp_h)), "light")]))
    if clutter:
        add_clutter(planner, clutter_rng, clutter)
    # the camera (held at 1.2-1.7 m by someone standing) keeps clear of everything up to 1.9 m
    boxes = [o.bounds() for o in planner.objects
             if o.category not in ("floor", "ceiling", "wall") and not o.flat]
    obstacles = np.array([[lo[0], lo[1], hi[0], hi[1]] for lo, hi in boxes
                          if lo[2] < 1.9]).reshape(-1, 4)
    return Room(size, scene_type, planner.objects, np.array([lx, ly, H - lamp_h - 0.08]),
                windows, obstacles)
