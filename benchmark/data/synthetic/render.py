"""Ray casting and shading of a room: true depth, colour radiance and raw labels of one view.

Rays are cast with Open3D's ``RaycastingScene`` (Embree; embreex measured as fast here, about
23 ms per 76,800 rays on one core, but Open3D is multi-threaded and returns normals). One ray
per depth pixel gives the depth image. The colour camera has ``scale`` × the resolution and
the same field of view, so most colour pixels lie between four depth samples on one flat face
(shapes carry face ids): their label is that face's, and their radiance is interpolated from
the four samples. Only the other colour pixels — silhouettes, small and curved parts, image
borders, about 7 % at 480×640 — get rays of their own and are shaded themselves. Shading is
thus done at ~1/3 of the colour pixels with sharp object boundaries at full resolution.

Shading is vectorised numpy on (3, N) arrays: solid-texture albedo (:mod:`textures`), the
ceiling light with soft shadows (a cube shadow map ray cast once per room, four-tap
percentage-closer filtering), lamps and windows as unshadowed lights, ambient light,
Blinn-Phong highlights (view-dependent) and emission (windows, lamp shades, ceiling light).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property

import numpy as np
import open3d as o3d

from scenecl.benchmark.data.synthetic.categories import raw_id
from scenecl.benchmark.data.synthetic.rooms import Room
from scenecl.benchmark.data.synthetic.styles import Lighting
from scenecl.benchmark.data.synthetic.textures import Material, albedo

_INVALID = np.iinfo(np.uint32).max
_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


@dataclass
class RoomScene:
    """A room ready to render: ray-casting scene plus per-triangle and per-material tables."""

    raycaster: o3d.t.geometry.RaycastingScene
    tri_normal: np.ndarray  # (T, 3) float32 unit normals
    tri_plane: np.ndarray  # (T,) int64 global face id
    tri_material: np.ndarray  # (T,) int16
    tri_label: np.ndarray  # (T,) uint16 raw category id (0 = unannotated)
    tri_object: np.ndarray  # (T,) int32 index of the triangle's object in the room
    materials: list[Material]
    lighting: Lighting
    light_pos: np.ndarray  # ceiling light
    lamps: np.ndarray  # (L, 3) bulbs of the lamps that are on
    windows: list[tuple[np.ndarray, np.ndarray]]
    window_color: np.ndarray
    shadow_map: ShadowMap

    @cached_property
    def _mat_tables(self):
        """Per-material arrays: specular, shininess, the cosine below which a highlight is
        negligible (< 1e-3), emission (M, 3) and missing-depth probability."""
        m = self.materials
        shin = np.array([x.shininess for x in m], np.float32)
        return (np.array([x.specular for x in m], np.float32), shin,
                np.exp(np.log(1e-3) / shin).astype(np.float32),
                np.array([x.emission for x in m], np.float32),
                np.array([x.depth_dropout for x in m], np.float32))


def build_scene(room: Room, materials: list[Material], part_materials: list[list[int]],
                lighting: Lighting, rng: np.random.Generator, nthreads: int = 0) -> RoomScene:
    """Triangles of every part, with their material, face and label; lamps switched on/off."""
    verts, tris, planes, mats, labels, objects = [], [], [], [], [], []
    nv = nplanes = 0
    lamps = []
    materials = list(materials)
    for index, (obj, mids) in enumerate(zip(room.objects, part_materials, strict=True)):
        label = raw_id(obj.category) if obj.annotated else 0
        lamp_on = obj.light is not None and rng.random() < 0.7
        if lamp_on:
            lamps.append(obj.light)
        for part, mid in zip(obj.parts, mids, strict=True):
            s = part.shape
            verts.append(s.vertices)
            tris.append(s.triangles + nv)
            planes.append(s.planes + nplanes)
            mats.append(np.full(len(s.triangles), mid))
            labels.append(np.full(len(s.triangles), label))
            objects.append(np.full(len(s.triangles), index))
            nv += len(s.vertices)
            nplanes += s.num_planes
            if part.family == "lampshade":
                m = materials[mid]
                gain = lighting.lamp_intensity if lamp_on else 0.0
                materials[mid] = dataclasses.replace(
                    m, emission=m.color * lighting.lamp_color * gain * 0.9)
    for i, m in enumerate(materials):  # light sources follow the room's lighting
        if m.pattern == "glass":
            materials[i] = dataclasses.replace(m, emission=m.emission * lighting.window_intensity)
        elif np.any(m.emission > 0) and m.pattern == "plain":
            materials[i] = dataclasses.replace(
                m, emission=m.emission * lighting.main_color * lighting.main_intensity)
    v = np.concatenate(verts).astype(np.float32)
    t = np.concatenate(tris).astype(np.uint32)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(o3d.core.Tensor(v), o3d.core.Tensor(t))  # type: ignore[call-overload]
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    glass = [m.color for m in materials if m.pattern == "glass"]
    wcol = np.mean(glass, 0) if glass else np.ones(3)
    return RoomScene(
        raycaster=rc,
        tri_normal=np.ascontiguousarray(n.T, np.float32),
        tri_plane=np.concatenate(planes),
        tri_material=np.concatenate(mats).astype(np.int16),
        tri_label=np.concatenate(labels).astype(np.uint16),
        tri_object=np.concatenate(objects).astype(np.int32),
        materials=materials,
        lighting=lighting,
        light_pos=room.main_light,
        lamps=np.array(lamps, float).reshape(-1, 3),
        windows=room.windows,
        window_color=(wcol / max(float(wcol @ _LUMA), 1e-6)).astype(np.float32),
        shadow_map=ShadowMap(rc, room.main_light, nthreads=nthreads),
    )


def pixel_rays(k: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Camera-frame ray directions (3, H·W) with z = 1 through pixel centres (u, v)."""
    h, w = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x = (u - k[0, 2]) / k[0, 0]
    y = (v - k[1, 2]) / k[1, 1]
    return np.stack([x.ravel(), y.ravel(), np.ones(h * w)]).astype(np.float32)


@dataclass
class ViewGrid:
    """Rays and depth-grid → colour-grid interpolation tables of one camera setup."""

    k_depth: np.ndarray
    k_color: np.ndarray
    depth_size: tuple[int, int]
    scale: int

    def __post_init__(self):
        h, w = self.depth_size
        s = self.scale
        self.color_size = (h * s, w * s)
        self.depth_rays = pixel_rays(self.k_depth, self.depth_size)
        self.color_rays = pixel_rays(self.k_color, self.color_size)
        # colour pixel U sits at depth-grid coordinate (U - (s - 1) / 2) / s, between
        # depth pixels u0 and u0 + 1 (the cell u0) with weight fu on u0 + 1
        uc = (np.arange(w * s) - (s - 1) / 2) / s
        vc = (np.arange(h * s) - (s - 1) / 2) / s
        u0, v0 = np.floor(uc).astype(int), np.floor(vc).astype(int)
        self.u0, self.v0 = np.clip(u0, 0, w - 2), np.clip(v0, 0, h - 2)
        self.fu = np.clip(uc - self.u0, 0, 1).astype(np.float32)
        self.fv = np.clip(vc - self.v0, 0, 1).astype(np.float32)
        inside = ((u0 >= 0) & (u0 + 1 < w))[None, :] & ((v0 >= 0) & (v0 + 1 < h))[:, None]
        cell = self.v0[:, None] * (w - 1) + self.u0[None, :]
        self.cell = np.where(inside, cell, -1).ravel()

    def upsample_hwc(self, img: np.ndarray) -> np.ndarray:
        """Bilinear (h, w, c) → (H, W, c) on this grid's pixel alignment (edges clamped)."""
        return _upsample_axis(_upsample_axis(img, self.scale, 1), self.scale, 0)


def _upsample_axis(img: np.ndarray, s: int, axis: int) -> np.ndarray:
    """×``s`` linear upsampling along ``axis``: output ``s·i + p`` sits at ``i + δ_p``,
    δ_p = (p - (s - 1) / 2) / s, between input ``i`` and its neighbour (by slicing)."""
    if s == 1:
        return img

    def along(sl):
        return (slice(None),) * axis + (sl,)

    n = img.shape[axis]
    prev = np.concatenate([img[along(slice(0, 1))], img[along(slice(0, n - 1))]], axis)
    nxt = np.concatenate([img[along(slice(1, n))], img[along(slice(n - 1, n))]], axis)
    shape = list(img.shape)
    shape[axis] *= s
    out = np.empty(shape, np.float32)
    for p in range(s):
        d = (p - (s - 1) / 2) / s
        out[along(slice(p, None, s))] = (1 - abs(d)) * img + abs(d) * (prev if d < 0 else nxt)
    return out


@dataclass
class View:
    """One rendered view: depth-grid maps, shaded samples and full-resolution labels.

    Radiance is kept as *samples*: the depth grid's ``h·w`` followed by the colour pixels
    ``rest`` that were ray cast themselves; :meth:`compose` turns any per-sample values into a
    colour-resolution image, so a camera model can work on the few samples before upsampling.
    """

    grid: ViewGrid
    depth: np.ndarray  # (h, w) float32 z-depth in metres, 0 = no surface
    depth_cos: np.ndarray  # (h, w) cosine between ray and surface normal
    depth_dropout: np.ndarray  # (h, w) material's missing-depth probability
    depth_albedo: np.ndarray  # (h, w) albedo luminance (dark surfaces lose depth)
    depth_points: np.ndarray  # (3, h·w) float32 world points of the depth pixels
    samples: np.ndarray  # (3, h·w + R) float32 linear radiance
    rest: np.ndarray  # (R,) flat colour-pixel indices of the extra samples
    label: np.ndarray  # (H, W) uint16 raw category ids
    instance: np.ndarray  # (H, W) int32 object index in the room, -1 = no surface

    def compose(self, values: np.ndarray) -> np.ndarray:
        """Per-sample values (N, c) → (H, W, c) image at colour resolution."""
        h, w = self.grid.depth_size
        H, W = self.grid.color_size
        out = self.grid.upsample_hwc(values[: h * w].reshape(h, w, -1)).reshape(H * W, -1)
        out[self.rest] = values[h * w:]
        return out.reshape(H, W, -1)

    @property
    def radiance(self) -> np.ndarray:
        """(H, W, 3) linear radiance."""
        return self.compose(np.ascontiguousarray(self.samples.T))


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _normalized(a: np.ndarray) -> np.ndarray:
    return a / np.maximum(np.sqrt(_dot(a, a)), 1e-6)


def _cast(scene: RoomScene, origin: np.ndarray, dirs: np.ndarray, nthreads: int):
    """First hits of rays from ``origin`` along ``dirs`` (3, N): t (inf = none), triangle."""
    rays = np.empty((dirs.shape[1], 6), np.float32)
    rays[:, :3] = origin
    rays[:, 3:] = dirs.T
    out = scene.raycaster.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)  # type: ignore[call-overload]
    prim = out["primitive_ids"].numpy()
    ok = prim != _INVALID
    t = np.where(ok, out["t_hit"].numpy(), np.inf).astype(np.float32)
    return t, np.where(ok, prim, 0).astype(np.int64), ok


class ShadowMap:
    """Distances from the ceiling light to the first surface, in a cube map around it.

    Ray cast once per room; a point is lit when it is not farther from the light than the
    map's surface in its direction. Bilinear percentage-closer filtering over the four nearest
    texels (and the per-face smoothing in :func:`render`) soften the shadow edges.
    """

    def __init__(self, raycaster, light: np.ndarray, size: int = 256, nthreads: int = 0):
        self.light = light.astype(np.float32)
        self.size = size
        a = ((np.arange(size) + 0.5) / size * 2 - 1).astype(np.float32)
        U, V = np.meshgrid(a, a)
        dirs = []
        for face in range(6):
            k, sign = face // 2, 1.0 if face % 2 == 0 else -1.0
            d = np.empty((3, size * size), np.float32)
            d[k] = sign
            d[(k + 1) % 3] = U.ravel()
            d[(k + 2) % 3] = V.ravel()
            dirs.append(d)
        d = np.concatenate(dirs, 1)
        rays = np.empty((d.shape[1], 6), np.float32)
        rays[:, :3] = self.light
        rays[:, 3:] = d.T
        t = raycaster.cast_rays(o3d.core.Tensor(rays), nthreads=nthreads)["t_hit"].numpy()  # type: ignore[call-overload]
        self.distance = np.where(np.isfinite(t), t * np.sqrt(_dot(d, d)), 1e3).astype(np.float32)

    def visibility(self, x: np.ndarray, n: np.ndarray) -> np.ndarray:
        """Fraction (N,) of the light reaching points ``x`` (3, N) with normals ``n``: the
        four map texels around the point's direction are tested and bilinearly weighted."""
        p = x + n * np.float32(0.02) - self.light[:, None]  # normal offset against acne
        k = np.abs(p).argmax(0)
        cols = np.arange(p.shape[1])
        major = p[k, cols]
        m = np.abs(major)
        S = self.size
        half = np.float32(S / 2)
        u = np.clip((p[(k + 1) % 3, cols] / m + 1) * half - 0.5, 0, S - 1.001)
        v = np.clip((p[(k + 2) % 3, cols] / m + 1) * half - 0.5, 0, S - 1.001)
        u0, v0 = u.astype(np.int32), v.astype(np.int32)
        fu, fv = u - u0, v - v0
        i00 = (2 * k + (major < 0)).astype(np.int32) * (S * S) + v0 * S + u0
        dist = np.sqrt(_dot(p, p))
        reach = dist - (np.float32(0.01) + np.float32(4.0 / S) * dist)  # minus the bias
        d = self.distance
        lit = [(reach < d[i00 + o]).astype(np.float32) for o in (0, 1, S, S + 1)]
        top = lit[0] + (lit[1] - lit[0]) * fu
        bottom = lit[2] + (lit[3] - lit[2]) * fu
        return top + (bottom - top) * fv


def _smooth_on_faces(values: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """3×3 mean of an (h, w) map over neighbours on the same face (soft shadow penumbrae)."""
    h, w = values.shape
    vp = np.pad(values, 1)
    fp = np.pad(faces, 1, constant_values=-2)
    acc = np.zeros_like(values)
    cnt = np.zeros_like(values)
    for dy in range(3):
        for dx in range(3):
            same = fp[dy: dy + h, dx: dx + w] == faces
            acc += np.where(same, vp[dy: dy + h, dx: dx + w], 0)
            cnt += same
    return acc / np.maximum(cnt, 1)


def _surface(scene: RoomScene, origin, dirs, nthreads):
    """Hit points, face-forward normals, triangles and hit mask of rays (3, N)."""
    t, prim, ok = _cast(scene, origin, dirs, nthreads)
    n = scene.tri_normal[:, prim]
    n = np.where(_dot(n, dirs) > 0, -n, n)
    x = origin[:, None] + dirs * np.where(ok, t, 0)
    return t, x, n, prim, ok


def render(scene: RoomScene, grid: ViewGrid, pose: np.ndarray, nthreads: int = 1) -> View:
    """Render ``scene`` from camera-to-world ``pose``.

    Colour pixels inside a flat face take depth, label and radiance interpolated from the four
    surrounding depth-grid samples (exact for depth and labels; radiance is shaded at the depth
    grid there); the others are ray cast and shaded themselves.
    """
    rot = pose[:3, :3].astype(np.float32)
    origin = pose[:3, 3].astype(np.float32)
    h, w = grid.depth_size
    H, W = grid.color_size

    # depth grid: one ray per depth pixel
    d_dirs = rot @ grid.depth_rays
    t_d, x_d, n_d, prim_d, ok_d = _surface(scene, origin, d_dirs, nthreads)
    face = np.where(ok_d, scene.tri_plane[prim_d], -1).reshape(h, w)

    # colour pixels not inside one face (silhouettes, small parts, borders) get their own ray
    f00 = face[:-1, :-1]
    flat = (f00 >= 0) & (f00 == face[:-1, 1:]) & (f00 == face[1:, :-1]) & (f00 == face[1:, 1:])
    interp = (grid.cell >= 0) & flat.ravel()[np.maximum(grid.cell, 0)]
    rest = np.flatnonzero(~interp)
    _, x_r, n_r, prim_r, ok_r = _surface(scene, origin, rot @ grid.color_rays[:, rest], nthreads)

    # shade depth samples and the extra colour samples together
    x_s = np.concatenate([x_d, x_r], 1)
    n_s = np.concatenate([n_d, n_r], 1)
    ok_s = np.concatenate([ok_d, ok_r])
    mat_s = scene.tri_material[np.concatenate([prim_d, prim_r])]
    vis = scene.shadow_map.visibility(x_s, n_s)
    vis[: h * w] = _smooth_on_faces(vis[: h * w].reshape(h, w), face).ravel()
    alb = _albedo(scene, mat_s, x_s, n_s)
    rad_s = _shade(scene, alb, mat_s, x_s, n_s, vis, origin)
    rad_s[:, ~ok_s] = 0

    label = _at_color_pixels(scene.tri_label, 0, grid, prim_d, ok_d, prim_r, ok_r, rest)
    instance = _at_color_pixels(scene.tri_object, -1, grid, prim_d, ok_d, prim_r, ok_r, rest)

    return View(
        grid=grid,
        depth=np.where(ok_d, t_d, 0).reshape(h, w).astype(np.float32),
        depth_cos=(np.abs(_dot(n_d, d_dirs)) / np.sqrt(_dot(d_dirs, d_dirs))).reshape(h, w),
        depth_dropout=scene._mat_tables[4][mat_s[: h * w]].reshape(h, w),
        depth_albedo=(_LUMA @ alb[:, : h * w]).reshape(h, w),
        depth_points=x_d,
        samples=rad_s,
        rest=rest,
        label=label.reshape(H, W).astype(np.uint16),
        instance=instance.reshape(H, W),
    )


def _at_color_pixels(per_triangle: np.ndarray, missing, grid: ViewGrid, prim_d, ok_d, prim_r,
                     ok_r, rest) -> np.ndarray:
    """A per-triangle value at every colour pixel (flat): a pixel inside one face takes the
    face's value from the depth grid, the others their own ray's; ``missing`` where no hit."""
    h, w = grid.depth_size
    at_depth = np.where(ok_d, per_triangle[prim_d], missing).reshape(h, w)
    out = at_depth[grid.v0][:, grid.u0].ravel()
    out[rest] = np.where(ok_r, per_triangle[prim_r], missing)
    return out


def _albedo(scene: RoomScene, mat: np.ndarray, x: np.ndarray, n: np.ndarray) -> np.ndarray:
    """Albedo (3, N); samples sorted by material, one vectorised texture call per material."""
    order = np.argsort(mat, kind="stable")  # radix sort on int16
    xs, ns = x[:, order], n[:, order]
    counts = np.bincount(mat, minlength=len(scene.materials))
    ends = np.cumsum(counts)
    sorted_albedo = np.empty((3, len(mat)), np.float32)
    for m in np.flatnonzero(counts):
        a, b = ends[m] - counts[m], ends[m]
        sorted_albedo[:, a:b] = albedo(scene.materials[m], xs[:, a:b], ns[:, a:b])
    out = np.empty_like(sorted_albedo)
    out[:, order] = sorted_albedo
    return out


def _shade(scene: RoomScene, alb, mat, x, n, vis, eye) -> np.ndarray:
    """Linear radiance (3, N): diffuse + ambient light on the albedo, highlights, emission.

    Light is summed as scalar irradiance per light colour (ceiling light, lamps, windows) and
    coloured once at the end.
    """
    lt = scene.lighting
    spec_k, shin, threshold, emission, _ = scene._mat_tables
    f32 = np.float32
    # highlights only on glossy samples: below 0.1 they are lost in the texture and noise
    glossy = np.flatnonzero(spec_k[mat] >= 0.1)
    gm = mat[glossy]
    s, e, thr = spec_k[gm], shin[gm], threshold[gm]
    n_g = n[:, glossy]
    view = _normalized(eye[:, None] - x[:, glossy])

    def highlight(lv, ndl, gain):
        """Blinn-Phong, peak growing with shininess; powers only where not negligible."""
        nh = _dot(n_g, _normalized(lv[:, glossy] + view))
        ndl, gain = ndl[glossy], gain[glossy]
        on = (nh > thr) & (ndl > 0)
        out = np.zeros(len(mat), np.float32)
        out[glossy[on]] = s[on] * (1 + e[on] / 40) * nh[on] ** e[on] * ndl[on] * gain[on]
        return out

    def towards(point):
        lv = point.astype(np.float32)[:, None] - x
        d2 = _dot(lv, lv)
        lv /= np.sqrt(d2)
        return lv, d2, np.clip(_dot(n, lv), 0, None)

    sky = f32(0.75) + f32(0.25) * n[2]
    lv, d2, ndl = towards(scene.light_pos)
    gain = vis * f32(lt.main_intensity * 4.0) / (f32(0.5) + d2)
    e_main = ndl * gain + f32(0.7 * lt.ambient) * sky
    s_main = highlight(lv, ndl, gain)
    e_lamp = np.zeros_like(e_main)
    for bulb in scene.lamps:  # lamps: warm, unshadowed, close range
        _, d2, ndl = towards(bulb)
        e_lamp += ndl / (f32(0.15) + d2)
    e_window = f32(0.3 * lt.ambient) * sky
    s_window = np.zeros_like(e_main)
    for centre, normal in scene.windows:  # windows: broad light into the room
        lv, d2, ndl = towards(centre)
        cos_w = np.clip(-_dot(normal.astype(np.float32)[:, None], lv), 0, None)
        gain = f32(lt.window_intensity * 1.5) * cos_w / (f32(0.6) + d2)
        e_window += gain * ndl
        s_window += highlight(lv, ndl, gain)

    def col(c):
        return np.asarray(c, np.float32)[:, None]

    main, window = col(lt.main_color), col(scene.window_color)
    lamp = col(lt.lamp_color * lt.lamp_intensity * 0.6)
    out = alb * (main * e_main + lamp * e_lamp + window * e_window)
    out += main * s_main + window * s_window
    glowing = np.flatnonzero(emission.any(1)[mat])
    out[:, glowing] += emission[mat[glowing]].T
    return out
