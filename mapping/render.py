"""Pseudo-labels: ray-trace the semantic mesh from a camera and read the class at each hit.

The ray caster is Open3D's ``RaycastingScene`` (Embree on all cores), built once per map and
reused for every pose. A hit reports its triangle; the pixel takes the class and confidence of
the voxel nearest to that triangle's centroid (looked up once per map by
:func:`scenecl.mapping.mesh.mesh_from_grid`; marching-cubes triangles are smaller than a voxel), so
rendering costs one gather per pixel on top of the ray cast. Pixels without a hit, or whose
confidence is below ``min_confidence``, are undefined (0).

Rays come from Open3D's ``create_rays_pinhole`` (pixel centres, z = 1 directions: ``t_hit`` is
z-depth). Measured here (2 cores, 320x640 rays, 130k-triangle room, machine otherwise idle):
Open3D ~17 ms per frame, embreex ~35 ms (its ``run`` is single-threaded), so Open3D it is;
with other processes competing for both cores the two are about equal.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import open3d as o3d
import open3d.core as o3c

from scenecl.mapping.camera import Size, as_intrinsic, is_valid_pose, resize_labels, world_to_camera
from scenecl.mapping.mesh import SemanticMesh
from scenecl.mapping.nyu40 import NUM_CLASSES
from scenecl.mapping.volume import SemanticVolume

Fallback = Literal["ignore", "prediction"]


class PseudoLabelRenderer:
    """Renders pseudo-labels of one map from any number of camera poses.

    ``source``: a :class:`SemanticVolume` (meshed here) or a :class:`SemanticMesh`.
    ``min_confidence``: pixels whose class probability is lower are undefined.
    """

    def __init__(self, source: SemanticVolume | SemanticMesh, min_confidence: float = 0.0):
        self.mesh = source.extract_mesh() if isinstance(source, SemanticVolume) else source
        if not 0.0 <= min_confidence <= 1.0:
            raise ValueError(f"min_confidence must be in [0, 1], got {min_confidence}")
        self.min_confidence = float(min_confidence)
        self._scene = o3d.t.geometry.RaycastingScene()
        if len(self.mesh):
            self._scene.add_triangles(
                o3c.Tensor.from_numpy(np.ascontiguousarray(self.mesh.vertices, np.float32)),
                o3c.Tensor.from_numpy(np.ascontiguousarray(self.mesh.triangles, np.uint32)),
            )
        # Per-triangle values with one extra "no hit" entry at index T (undefined).
        tri = self.mesh.triangle
        defined = (tri.labels > 0) & (tri.confidence >= self.min_confidence)
        self._labels = np.append(np.where(defined, tri.labels, 0), 0).astype(np.uint8)
        self._conf = np.append(np.where(defined, tri.confidence, 0), 0).astype(np.float32)
        self._defined = np.append(defined, False)

    # -- ray casting --------------------------------------------------------------------------
    @property
    def raycasting_scene(self) -> o3d.t.geometry.RaycastingScene:
        """The Open3D scene holding the mesh (built once per map)."""
        return self._scene

    def cast(self, pose: np.ndarray, intrinsic: np.ndarray, size: Size) -> dict[str, np.ndarray]:
        """Ray cast through every pixel centre: Open3D's hit record as numpy arrays
        (``t_hit`` is z-depth, ``primitive_ids`` the triangle, ``INVALID_ID`` for no hit)."""
        if not is_valid_pose(pose):
            raise ValueError("pose must be a finite rigid 4x4 camera-to-world matrix")
        h, w = int(size[0]), int(size[1])
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            o3c.Tensor(as_intrinsic(intrinsic), o3c.float64),
            o3c.Tensor(world_to_camera(pose), o3c.float64),
            w,
            h,
        )
        return {k: v.numpy() for k, v in self._scene.cast_rays(rays).items()}

    def hit_triangles(self, pose: np.ndarray, intrinsic: np.ndarray, size: Size) -> np.ndarray:
        """``(h, w)`` triangle hit by each pixel's ray; ``len(mesh)`` where there is none."""
        prim = self.cast(pose, intrinsic, size)["primitive_ids"]
        # INVALID_ID (2^32 - 1) → the extra entry; intp indices make ``take`` fast.
        return np.minimum(prim, np.uint32(len(self.mesh))).astype(np.intp)

    # -- pseudo-labels ------------------------------------------------------------------------
    def render(
        self, pose: np.ndarray, intrinsic: np.ndarray, size: Size
    ) -> tuple[np.ndarray, np.ndarray]:
        """``(labels, confidence)`` at ``size`` (h, w): uint8 NYU40 ids (0 = undefined) and
        float32 probability of the rendered class (0 where undefined)."""
        tri = self.hit_triangles(pose, intrinsic, size)
        return self._labels.take(tri), self._conf.take(tri)

    def render_soft(self, pose: np.ndarray, intrinsic: np.ndarray, size: Size) -> np.ndarray:
        """``(h, w, 40)`` float16 posterior over NYU40 ids 1..40; all zeros where undefined."""
        tri = self.hit_triangles(pose, intrinsic, size)
        post = self.mesh.triangle.posterior
        soft = np.zeros((*tri.shape, NUM_CLASSES), np.float16)
        hit = self._defined[tri]
        soft[hit] = post[tri[hit]]
        return soft


def apply_fallback(
    pseudo: np.ndarray, prediction: np.ndarray | None, mode: Fallback = "prediction"
) -> np.ndarray:
    """Fill undefined (0) pseudo-label pixels: ``ignore`` leaves them 0 (ignored by the loss),
    ``prediction`` takes the frame's own prediction there. A prediction at another resolution is
    resampled to the pseudo-label's by nearest neighbour (labels must not be interpolated)."""
    if mode == "ignore":
        return pseudo
    if mode != "prediction":
        raise ValueError(f"fallback must be 'ignore' or 'prediction', got {mode!r}")
    if prediction is None:
        raise ValueError("fallback 'prediction' needs the frame's prediction")
    pred = resize_labels(np.asarray(prediction), pseudo.shape[:2]).astype(pseudo.dtype)
    return np.where(pseudo == 0, pred, pseudo)
