"""Pinhole camera helpers shared by fusion and rendering.

Pixel convention (Open3D's, used everywhere in ``mapping``): pixel ``(row i, col j)`` covers the
continuous image coordinates ``[j, j+1) x [i, i+1)``, so its centre is ``(j + 0.5, i + 0.5)`` and a
projected point ``(u, v)`` falls into pixel ``(floor(v), floor(u))``. Open3D's TSDF integration
(truncating ``u, v``) and ``RaycastingScene.create_rays_pinhole`` (``+0.5``) agree with this.
Rays are unnormalised with camera ``z = 1``, so a ray parameter is a z-depth.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

Size = tuple[int, int]  # (height, width)


def as_intrinsic(K: np.ndarray, what: str = "intrinsic") -> np.ndarray:
    """3x3 float64 pinhole matrix from a 3x3 or 4x4 (ScanNet) matrix."""
    K = np.asarray(K, dtype=np.float64)
    if K.shape == (4, 4):
        K = K[:3, :3]
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError(f"{what}: expected a finite 3x3 or 4x4 pinhole matrix, got {K.tolist()}")
    return np.ascontiguousarray(K)


def scale_intrinsics(K: np.ndarray, from_size: Size, to_size: Size) -> np.ndarray:
    """Intrinsics of the same camera resampled from ``from_size`` to ``to_size`` (h, w).

    With pixel edges at integer coordinates, resampling is a pure scaling of the image plane.
    """
    K = as_intrinsic(K).copy()
    sy, sx = to_size[0] / from_size[0], to_size[1] / from_size[1]
    K[0, :] *= sx
    K[1, :] *= sy
    K[2, :] = (0.0, 0.0, 1.0)
    return K


def _nearest_source(n_src: int, n_dst: int) -> np.ndarray:
    # Pillow's NEAREST resize, reproduced exactly (the frame cache and every reference number
    # were made with it): pixel centres stepped by n_src / n_dst, accumulated in float64, then
    # truncated. A centre that falls exactly on a pixel edge may land on either side of it.
    pos = np.full(n_dst, n_src / n_dst)
    pos[0] *= 0.5
    return np.minimum(np.cumsum(pos).astype(np.intp), n_src - 1)


def resize_labels(labels: np.ndarray, size: Size) -> np.ndarray:
    """Nearest-neighbour resampling of a label image ``(H, W, ...)`` to ``size`` (h, w): each
    pixel takes the source pixel under its centre, as Pillow's ``Image.NEAREST`` does."""
    h, w = int(size[0]), int(size[1])
    H, W = labels.shape[:2]
    if (H, W) == (h, w):
        return labels
    return labels[_nearest_source(H, h)[:, None], _nearest_source(W, w)[None, :]]


def subsample_intrinsics(K: np.ndarray, stride: int) -> np.ndarray:
    """Intrinsics of the image ``img[::stride, ::stride]``: its pixel ``(i, j)`` is the original
    pixel ``(stride i, stride j)`` and has the same ray through its centre."""
    K = as_intrinsic(K).copy()
    K[0, 0] /= stride
    K[1, 1] /= stride
    K[0, 2] = (K[0, 2] - 0.5) / stride + 0.5
    K[1, 2] = (K[1, 2] - 0.5) / stride + 0.5
    return K


def is_valid_pose(pose: np.ndarray | None) -> bool:
    """A usable camera-to-world pose: 4x4, finite, rigid (ScanNet marks bad ones with -inf)."""
    if pose is None:
        return False
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (4, 4) or not np.isfinite(pose).all():
        return False
    # np.allclose's tests (|a - b| <= atol + rtol |b|, rtol 1e-5) written out: a call per frame
    R = pose[:3, :3]
    return bool((np.abs(R @ R.T - _EYE3) <= _RIGID_TOL).all()
                and (np.abs(pose[3] - _LAST_ROW) <= _LAST_ROW_TOL).all())


_EYE3 = np.eye(3)
_RIGID_TOL = 1e-3 + 1e-5 * _EYE3  # R R^T = I within 1e-3
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_LAST_ROW_TOL = 1e-8 + 1e-5 * _LAST_ROW  # np.allclose's default atol


def world_to_camera(pose_c2w: np.ndarray) -> np.ndarray:
    """The extrinsic Open3D wants: inverse of the camera-to-world pose, float64, contiguous."""
    pose = np.asarray(pose_c2w, dtype=np.float64)
    R, t = pose[:3, :3], pose[:3, 3]
    ext = np.eye(4)
    ext[:3, :3] = R.T
    ext[:3, 3] = -R.T @ t
    return ext


def _key(K: np.ndarray) -> tuple[float, ...]:
    return tuple(np.round(as_intrinsic(K).ravel(), 9).tolist())


@lru_cache(maxsize=16)
def _pixel_rays(key: tuple[float, ...], h: int, w: int) -> np.ndarray:
    fx, _, cx, _, fy, cy = key[:6]
    x = ((np.arange(w, dtype=np.float64) + 0.5 - cx) / fx).astype(np.float32)
    y = ((np.arange(h, dtype=np.float64) + 0.5 - cy) / fy).astype(np.float32)
    rays = np.empty((h, w, 3), np.float32)
    rays[..., 0] = x[None, :]
    rays[..., 1] = y[:, None]
    rays[..., 2] = 1.0
    rays.setflags(write=False)
    return rays


def pixel_rays(K: np.ndarray, size: Size) -> np.ndarray:
    """Camera-frame ray through each pixel centre, ``(h, w, 3)`` float32 with z = 1 (cached)."""
    return _pixel_rays(_key(K), int(size[0]), int(size[1]))


@lru_cache(maxsize=16)
def _pixel_correspondence(
    src_key: tuple[float, ...], src_h: int, src_w: int, dst_key: tuple[float, ...], dst_h: int,
    dst_w: int,
) -> np.ndarray:
    fx, _, cx, _, fy, cy = dst_key[:6]
    rays = _pixel_rays(src_key, src_h, src_w)
    u = np.floor(rays[..., 0].astype(np.float64) * fx + cx).astype(np.int64)
    v = np.floor(rays[..., 1].astype(np.float64) * fy + cy).astype(np.int64)
    inside = (u >= 0) & (u < dst_w) & (v >= 0) & (v < dst_h)
    flat = np.where(inside, v * dst_w + u, -1).ravel()
    flat.setflags(write=False)
    return flat


def pixel_correspondence(
    src_K: np.ndarray, src_size: Size, dst_K: np.ndarray, dst_size: Size
) -> np.ndarray:
    """For each source pixel, the flat index of the destination pixel its centre falls into
    (-1 outside), for two pinhole cameras sharing a pose, e.g. depth → colour (cached).

    Because both cameras share the optical centre, this does not depend on depth.
    """
    return _pixel_correspondence(
        _key(src_K), int(src_size[0]), int(src_size[1]),
        _key(dst_K), int(dst_size[0]), int(dst_size[1]),
    )
