"""Semantic TSDF volume: Open3D's TSDF fusion plus per-voxel NYU40 label counts.

Geometry (``tsdf``, ``weight``) lives in an Open3D ``VoxelBlockGrid`` and is fused by Open3D's own
``integrate``. Semantics are a custom vectorised pass: every depth pixel with a label is
back-projected, the voxel nearest to its surface point (``round(p / voxel_size)``) counts one
vote for the label (Kimera's per-point Bayesian update, see :mod:`scenecl.mapping.evidence`). Only
surface voxels carry evidence, which is what the mesh vertices and ray hits look up. The label
of a depth pixel is read in the label image (own resolution and intrinsics, same pose) under
the pixel's centre. With ``label_stride`` n only every n-th pixel per direction votes: at 3 cm
and 320x640 depth neighbouring pixels hit the same voxel anyway (about 6 per voxel side at
3 m), and n = 2 gave the same GT-Pse accuracy and coverage at a quarter of the cost.

Typical use::

    vol = SemanticVolume(voxel_size=0.03)
    for f in frames:
        vol.integrate(f.depth, K_depth, f.pose, labels=f.label, label_intrinsic=K_color)
    mesh = vol.extract_mesh()
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import numpy as np
import open3d as o3d
import open3d.core as o3c

from scenecl.mapping import evidence
from scenecl.mapping.camera import (
    as_intrinsic,
    is_valid_pose,
    pixel_correspondence,
    pixel_rays,
    subsample_intrinsics,
    world_to_camera,
)
from scenecl.mapping.mesh import SemanticMesh, mesh_from_grid
from scenecl.mapping.nyu40 import NUM_CLASSES

BLOCK_RESOLUTION = 8  # voxels per TSDF block side: fastest Open3D integration at 3 cm here
OPTIONS = (
    "voxel_size", "truncation_voxels", "depth_min", "depth_max", "measurement_prob",
    "block_count", "weight_threshold", "label_stride", "device",
)
LABEL_SAMPLES_AT_DEPTH_MAX = 1.5  # auto label stride: depth samples per voxel side at depth_max


def open3d_device(device: str = "auto") -> o3c.Device:
    """``cpu``, ``cuda`` / ``cuda:N`` or ``auto`` (CUDA when Open3D was built with it and a GPU
    is visible) → an Open3D device."""
    name = str(device).lower()
    if name == "auto":
        name = "cuda:0" if o3c.cuda.is_available() else "cpu:0"
    if name == "cpu":
        name = "cpu:0"
    if name == "cuda":
        name = "cuda:0"
    if name.startswith("cuda") and not o3c.cuda.is_available():
        raise ValueError(f"mapping.device={device!r}: Open3D sees no CUDA device; use 'cpu'")
    try:
        return o3c.Device(name.upper())
    except RuntimeError:
        raise ValueError(
            f"mapping.device={device!r}: use 'cpu', 'cuda', 'cuda:N' or 'auto'"
        ) from None


class SemanticVolume:
    """TSDF + NYU40 class evidence on a sparse voxel grid.

    Options (named like ``MappingConfig`` fields): ``voxel_size`` (m), ``truncation_voxels``
    (TSDF truncation in voxels), ``depth_min``/``depth_max`` (m, readings outside are ignored),
    ``measurement_prob`` (Kimera's p, the posterior's temperature), ``block_count`` (initial
    hash capacity in 8³ blocks; grows on demand), ``weight_threshold`` (minimum TSDF weight of
    a meshed voxel), ``label_stride`` (every n-th depth pixel in each direction casts a class
    vote; 0 = auto: the largest n that still gives a voxel at ``depth_max`` 1.5 samples per
    side, 2 at 3 cm for a 640-pixel-wide depth camera), ``device`` (``cpu``, ``cuda``,
    ``auto``: where the TSDF lives; the label counts are always on the host).
    """

    def __init__(
        self,
        voxel_size: float = 0.03,
        truncation_voxels: float = 4.0,
        depth_min: float = 0.1,
        depth_max: float = 5.0,
        measurement_prob: float = 0.6,
        block_count: int = 4000,
        weight_threshold: float = 1.0,
        label_stride: int = 0,
        device: str = "auto",
    ):
        if voxel_size <= 0 or truncation_voxels <= 0:
            raise ValueError("voxel_size and truncation_voxels must be positive")
        if not 0 <= depth_min < depth_max:
            raise ValueError(f"need 0 <= depth_min < depth_max, got {depth_min}, {depth_max}")
        evidence._log_odds(measurement_prob)  # validates
        self.voxel_size = float(voxel_size)
        self.truncation_voxels = float(truncation_voxels)
        self.depth_min = float(depth_min)
        self.depth_max = float(depth_max)
        self.measurement_prob = float(measurement_prob)
        self.weight_threshold = float(weight_threshold)
        if int(label_stride) < 0:
            raise ValueError(f"label_stride must be >= 0 (0 = auto), got {label_stride}")
        self.label_stride = int(label_stride)
        self.device = open3d_device(device)
        self._grid = o3d.t.geometry.VoxelBlockGrid(
            ("tsdf", "weight"), (o3c.float32, o3c.float32), ((1,), (1,)),
            self.voxel_size, BLOCK_RESOLUTION, int(block_count), self.device,
        )
        self.counts = evidence.ClassCounts(self.voxel_size, max(int(block_count) // 2, 64))
        self.frames_integrated = 0
        self._work: dict = {}  # per-frame work arrays of the label pass, by depth shape

    @classmethod
    def from_config(cls, mapping_cfg: Any, **overrides: Any) -> SemanticVolume:
        """Build from a ``MappingConfig`` (or any object/dict with those attribute names)."""
        get = mapping_cfg.get if isinstance(mapping_cfg, dict) else (
            lambda k, d=None: getattr(mapping_cfg, k, d)
        )
        opts = {k: get(k) for k in OPTIONS if get(k) is not None}
        opts.update(overrides)
        return cls(**opts)

    # -- fusion -----------------------------------------------------------------------------
    def integrate(
        self,
        depth: np.ndarray,
        depth_intrinsic: np.ndarray,
        pose_c2w: np.ndarray,
        labels: np.ndarray | None = None,
        label_intrinsic: np.ndarray | None = None,
    ) -> bool:
        """Fuse one frame; returns False (and changes nothing) for an invalid pose or a frame
        without valid depth (or with so few valid pixels that Open3D's block search misses them).

        ``depth``: ``(h, w)`` float metres, 0 or NaN = missing. ``labels``: uint8 NYU40 ids at
        their own resolution with ``label_intrinsic`` (default: the depth intrinsics); 0 =
        unlabeled, ignored. Colour and depth cameras share the pose.
        """
        if not is_valid_pose(pose_c2w):
            return False
        depth = np.asarray(depth, dtype=np.float32)
        if depth.ndim != 2:
            raise ValueError(f"depth must be a 2-D array in metres, got shape {depth.shape}")
        K = as_intrinsic(depth_intrinsic, "depth_intrinsic")
        # NaN and infinities fail a comparison: no separate finiteness pass. 0 is missing
        # depth also when depth_min is 0 (tiny: the smallest normal float32 above 0).
        valid = (depth >= (self.depth_min or np.finfo(np.float32).tiny)) & (depth <= self.depth_max)
        if not valid.any():
            return False
        depth = np.where(valid, depth, np.float32(0.0))
        pose = np.asarray(pose_c2w, dtype=np.float64)
        if not self._integrate_tsdf(depth, K, pose):
            return False
        if labels is not None:
            self._integrate_labels(depth, valid, K, pose, labels, label_intrinsic)
        self.frames_integrated += 1
        return True

    def _integrate_tsdf(self, depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> bool:
        """Open3D's TSDF fusion of the frame; False if it touches no block (nothing fused)."""
        image = o3d.t.geometry.Image(o3c.Tensor.from_numpy(depth)).to(self.device)
        intrinsic = o3c.Tensor(K, o3c.float64)
        extrinsic = o3c.Tensor(world_to_camera(pose), o3c.float64)
        args = (1.0, self.depth_max, self.truncation_voxels)
        try:
            blocks = self._grid.compute_unique_block_coordinates(image, intrinsic, extrinsic, *args)
        except RuntimeError as e:  # Open3D samples pixels on a grid: a few valid ones may miss it
            if "No block is touched" in str(e):
                return False
            raise
        self._grid.integrate(blocks, image, intrinsic, extrinsic, *args)
        return True

    def _integrate_labels(
        self,
        depth: np.ndarray,
        valid: np.ndarray,
        K: np.ndarray,
        pose: np.ndarray,
        labels: np.ndarray,
        label_intrinsic: np.ndarray | None,
    ) -> None:
        labels = np.asarray(labels)
        if labels.ndim != 2:
            raise ValueError(f"labels must be a 2-D array of NYU40 ids, got shape {labels.shape}")
        if labels.dtype != np.uint8:
            labels = np.where((labels >= 0) & (labels <= NUM_CLASSES), labels, 0).astype(np.uint8)
        K_label = K if label_intrinsic is None else as_intrinsic(label_intrinsic, "label_intrinsic")
        stride = self.stride_for(K)
        if stride > 1:  # neighbouring pixels see the same voxel: every n-th one votes
            depth = np.ascontiguousarray(depth[::stride, ::stride])
            valid = valid[::stride, ::stride]
            K = subsample_intrinsics(K, stride)
        # Label under each depth pixel's centre; index -1 (outside) reads the appended 0.
        to_label = pixel_correspondence(K, depth.shape, K_label, labels.shape)
        lab = np.append(labels.ravel(), np.uint8(0)).take(to_label)
        np.multiply(lab, valid.ravel(), out=lab)
        if lab.max() > NUM_CLASSES:
            lab[lab > NUM_CLASSES] = 0
        # Surface voxel of every pixel, coordinate by coordinate: (R / s) (z * ray) + t / s.
        # Work arrays are kept between frames: fresh large temporaries cost page faults.
        b = self._buffers(depth.shape)
        rays = pixel_rays(K, depth.shape)
        z, acc, tmp, vox = depth, b["acc"], b["tmp"], b["vox"]
        x = np.multiply(z, rays[0, :, 0], out=b["x"])
        y = np.multiply(z, rays[:, :1, 1], out=b["y"])
        M = (pose[:3] / self.voxel_size).astype(np.float32)
        for i in range(3):
            np.multiply(x, M[i, 0], out=acc)
            acc += np.multiply(y, M[i, 1], out=tmp)
            acc += np.multiply(z, M[i, 2], out=tmp)
            acc += M[i, 3]
            vox[i] = np.rint(acc, out=acc).ravel()
        # Neighbouring pixels mostly see the same voxel and label: count runs along rows
        # (a run may continue into the next row only if voxel and label agree, so it is exact).
        change, differs = b["change"], b["differs"]
        np.not_equal(lab[1:], lab[:-1], out=change[1:])
        for i in range(3):
            change[1:] |= np.not_equal(vox[i, 1:], vox[i, :-1], out=differs)
        starts = np.flatnonzero(change)
        lengths = np.diff(starts, append=depth.size)
        keep = np.flatnonzero(lab.take(starts))
        starts, lengths = starts.take(keep), lengths.take(keep)
        if len(starts):
            self.counts.add(vox.take(starts, axis=1), lab.take(starts), lengths)

    def stride_for(self, K: np.ndarray) -> int:
        """Pixel stride of the class votes for a depth camera ``K`` (see ``label_stride``)."""
        if self.label_stride:
            return self.label_stride
        px_per_voxel = min(K[0, 0], K[1, 1]) * self.voxel_size / self.depth_max
        return max(1, int(px_per_voxel / LABEL_SAMPLES_AT_DEPTH_MAX))

    def _buffers(self, shape: tuple[int, int]) -> dict[str, np.ndarray]:
        if self._work.get("shape") != shape:
            n = shape[0] * shape[1]
            change = np.empty(n, bool)
            change[0] = True  # the first pixel starts a run
            self._work = {
                "shape": shape, "vox": np.empty((3, n), np.int32), "change": change,
                "differs": np.empty(n - 1, bool),
                **{k: np.empty(shape, np.float32) for k in ("x", "y", "acc", "tmp")},
            }
        return self._work

    # -- queries ----------------------------------------------------------------------------
    def class_counts(self, points: np.ndarray) -> np.ndarray:
        """``(N, 40)`` label counts of the voxels nearest to world points ``(N, 3)``."""
        return self.counts.lookup(evidence.voxel_indices(points, self.voxel_size))

    def posterior(self, points: np.ndarray) -> np.ndarray:
        """``(N, 40)`` float32 posterior over NYU40 ids 1..40 (uniform where no evidence)."""
        return evidence.posterior(self.class_counts(points), self.measurement_prob)

    def entropy(self, points: np.ndarray) -> np.ndarray:
        """Posterior entropy (nats) at world points; log(40) where no evidence."""
        return evidence.entropy(self.class_counts(points), self.measurement_prob)

    def labelled_voxels(self, with_frames: bool = False) -> tuple[np.ndarray, ...]:
        """Centres (m, ``(M, 3)`` float32) and counts ``(M, 40)`` of all labelled voxels;
        ``with_frames``: also how many integrated frames voted in each ``(M,)``."""
        coords, *rest = self.counts.voxels(with_frames)
        return coords.astype(np.float32) * np.float32(self.voxel_size), *rest

    def tsdf_at(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Stored TSDF (normalised to [-1, 1]) and weight of the voxels nearest to world points
        (NaN / 0 where the voxel is not allocated)."""
        vox = evidence.voxel_indices(points, self.voxel_size).T
        r = BLOCK_RESOLUTION
        hashmap = self._grid.hashmap()
        block = np.ascontiguousarray(np.floor_divide(vox, r))
        buf, found = hashmap.find(o3c.Tensor.from_numpy(block).to(self.device))
        buf, found = buf.cpu().numpy(), found.cpu().numpy().astype(bool)
        tsdf = np.full(len(vox), np.nan, np.float32)
        weight = np.zeros(len(vox), np.float32)
        if not found.any():
            return tsdf, weight
        buf = buf[found]
        used = np.zeros(hashmap.capacity(), bool)
        used[buf] = True
        blocks = np.flatnonzero(used).astype(np.int32)
        which = np.cumsum(used, dtype=np.intp) - 1  # buffer index → row of ``blocks``
        # Open3D lists the r³ voxels of each block asked for (block by block) with their
        # coordinates: find the queried voxels by coordinate, not by Open3D's memory layout.
        coords, flat = self._grid.voxel_coordinates_and_flattened_indices(
            o3c.Tensor.from_numpy(blocks).to(self.device)
        )
        coords = np.rint(coords.cpu().numpy() * np.float32(1.0 / self.voxel_size)).astype(np.int32)
        table = np.empty((len(blocks), r**3), np.int64)
        table[np.arange(len(coords)) // r**3, _local_index(coords, r)] = flat.cpu().numpy().ravel()
        idx = table[which[buf], _local_index(vox[found], r)]
        tsdf[found] = self._grid.attribute("tsdf").cpu().numpy().reshape(-1)[idx]
        weight[found] = self._grid.attribute("weight").cpu().numpy().reshape(-1)[idx]
        return tsdf, weight

    @property
    def num_voxels(self) -> int:
        """Voxels carrying class evidence."""
        return self.counts.voxel_count

    def mean_confidence(self) -> float:
        """Mean confidence over the voxels carrying evidence (0 for an empty map)."""
        _, counts = self.counts.voxels()
        if len(counts) == 0:
            return 0.0
        return float(evidence.confidence(counts, self.measurement_prob).mean())

    def extract_mesh(self, weight_threshold: float | None = None) -> SemanticMesh:
        """Marching-cubes mesh with per-vertex and per-triangle class evidence.

        ``weight_threshold``: voxels observed fewer times are not meshed (default: the volume's).
        """
        w = self.weight_threshold if weight_threshold is None else float(weight_threshold)
        return mesh_from_grid(self._grid, self.counts, self.measurement_prob, w)

    @property
    def tsdf_block_count(self) -> int:
        return self._grid.hashmap().size()

    def memory_bytes(self) -> int:
        """Bytes allocated by the map: TSDF blocks (hash capacity x 8³ x (tsdf + weight) + key)
        plus the class-evidence store; not the per-frame work arrays (~30 B per depth pixel)."""
        hashmap = self._grid.hashmap()
        per_block = BLOCK_RESOLUTION**3 * 8 + 3 * 4
        return int(hashmap.capacity() * per_block + self.counts.memory_bytes())

    @property
    def grid(self) -> o3d.t.geometry.VoxelBlockGrid:
        """The underlying Open3D grid (TSDF and weight only)."""
        return self._grid


extract_mesh = SemanticVolume.extract_mesh  # function form: extract_mesh(volume)


def _local_index(vox: np.ndarray, r: int) -> np.ndarray:
    """Position of ``(N, 3)`` integer voxels inside their block (side ``r``, a power of two),
    in an order of our own."""
    m = r - 1
    return ((vox[:, 2] & m) * r + (vox[:, 1] & m)) * r + (vox[:, 0] & m)


def fuse_frames(frames: Iterable[tuple], **options: Any) -> SemanticVolume:
    """Fuse ``(depth, depth_K, pose_c2w, labels, label_K)`` tuples into a new volume.

    ``labels``/``label_K`` may be None. Frames with invalid pose or no depth are skipped;
    ``volume.frames_integrated`` tells how many were used.
    """
    volume = SemanticVolume(**options)
    for item in frames:
        depth, depth_K, pose, labels, label_K = item
        volume.integrate(depth, depth_K, pose, labels=labels, label_intrinsic=label_K)
    return volume
