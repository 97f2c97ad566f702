"""Semantic TSDF volume: Open3D's TSDF fusion plus per-voxel NYU40 label counts.

Geometry (``tsdf``, ``weight``) lives in an Open3D ``VoxelBlockGrid`` and is fused by Open3D's own
``integrate``, on the blocks Open3D's own search would give it, found by a compiled loop of ours
(:meth:`SemanticVolume.touched_blocks`, four times faster). Semantics are our own pass, compiled
by numba (a few loops over the pixels in place of a dozen numpy passes over them): every depth
pixel with a label is back-projected, the voxel nearest to its surface point
(``round(p / voxel_size)``) counts one vote for the label (Kimera's per-point Bayesian update,
see :mod:`scenecl.mapping.evidence`). Only surface voxels carry evidence, which is what the mesh
vertices and ray hits look up. The label of a depth pixel is read in the label image (own
resolution and intrinsics, same pose) under the pixel's centre. With ``label_stride`` n only
every n-th pixel per direction votes: at 3 cm and 320x640 depth neighbouring pixels hit the same
voxel anyway (about 6 per voxel side at 3 m), and n = 2 gave the same GT-Pse accuracy and
coverage at a quarter of the cost.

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
from numba import njit

from scenecl.mapping import evidence
from scenecl.mapping.camera import (
    Size,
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
TOUCH_STRIDE = 4  # Open3D's block search reads every 4th depth pixel in each direction
TOUCH_STEPS = 3  # and samples the truncation band at 4 points along each ray
TOUCH_DENSE_CELLS = 1 << 22  # a frame's box of blocks up to this many cells: a bitmap
LABEL_SAMPLES_AT_DEPTH_MAX = 1.5  # auto label stride: depth samples per voxel side at depth_max
VOTE_TABLE = 1 << 15  # entries of the table that merges a frame's repeated votes (128 KiB)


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
            ("tsdf", "weight"), (o3c.float32, o3c.float32), ((1,), (1,)),  # type: ignore[arg-type]
            self.voxel_size, BLOCK_RESOLUTION, int(block_count), self.device,
        )
        self.counts = evidence.ClassCounts(self.voxel_size, max(int(block_count) // 2, 64))
        self.frames_integrated = 0
        self._work: dict = {}  # the label pass's camera geometry and work arrays (see below)

    @classmethod
    def from_config(cls, mapping_cfg: Any, **overrides: Any) -> SemanticVolume:
        """Build from a ``MappingConfig`` (or any object/dict with those attribute names)."""
        get = mapping_cfg.get if isinstance(mapping_cfg, dict) else (
            lambda k, d=None: getattr(mapping_cfg, k, d)
        )
        opts: dict[str, Any] = {k: get(k) for k in OPTIONS if get(k) is not None}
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
        without valid depth (or with so few valid pixels that the block search misses them).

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
        # Missing or out-of-range readings become 0 (Open3D's "no depth"), also when depth_min
        # is 0 (then the smallest normal float32 above 0 is the limit); NaN fails the test.
        # The limits compare as float32, like the readings.
        lo = np.float32(self.depth_min) or np.finfo(np.float32).tiny
        depth, any_valid = _masked_depth(depth, lo, np.float32(self.depth_max))
        if not any_valid:
            return False
        pose = np.asarray(pose_c2w, dtype=np.float64)
        tsdf = self._tsdf_fusion(depth, K, pose)
        if tsdf is None:
            return False
        if labels is not None:  # first: the depth is still in the cache
            self._integrate_labels(depth, K, pose, labels, label_intrinsic)
        self._grid.integrate(*tsdf)
        self.frames_integrated += 1
        return True

    def _tsdf_fusion(self, depth: np.ndarray, K: np.ndarray, pose: np.ndarray) -> tuple | None:
        """The arguments of Open3D's TSDF fusion of the frame (``VoxelBlockGrid.integrate``);
        None if it touches no block (nothing to fuse)."""
        extrinsic = world_to_camera(pose)
        blocks = self.touched_blocks(depth, K, extrinsic)
        if len(blocks) == 0:
            return None
        image = o3d.t.geometry.Image(o3c.Tensor.from_numpy(depth)).to(self.device)
        return (o3c.Tensor.from_numpy(blocks).to(self.device), image, o3c.Tensor(K, o3c.float64),
                o3c.Tensor(extrinsic, o3c.float64), 1.0, self.depth_max, self.truncation_voxels)

    def touched_blocks(self, depth: np.ndarray, K: np.ndarray, extrinsic: np.ndarray,
                       dense_cells: int = TOUCH_DENSE_CELLS) -> np.ndarray:
        """``(N, 3)`` int32 coordinates of the TSDF blocks that a masked float32 ``depth``
        (0 = none) seen with world-to-camera ``extrinsic`` touches, sorted by ``(z, y, x)``.

        The blocks of Open3D's ``compute_unique_block_coordinates``, found by our compiled
        :func:`_touched_blocks` with the same float32 operations (Open3D puts every sample
        into a concurrent set: 40 % of its TSDF fusion here). ``dense_cells``: the largest box
        of blocks deduplicated by a bitmap (a larger one is sorted)."""
        size = np.float32(self.voxel_size)
        return _touched_blocks(
            depth, *(np.float32(K[i, j]) for i, j in ((0, 0), (1, 1), (0, 2), (1, 2))),
            _open3d_pose(extrinsic), size * np.float32(self.truncation_voxels),
            np.float32(self.depth_max), size * np.float32(BLOCK_RESOLUTION), dense_cells,
        )

    def _integrate_labels(
        self,
        depth: np.ndarray,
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
        stride, ray_x, ray_y, to_label, work = self._vote_geometry(K, depth.shape, K_label,
                                                                   labels.shape)
        vox, lab, count, seen = work
        entries = _frame_votes(depth, stride, ray_x, ray_y, to_label,
                               np.ascontiguousarray(labels).reshape(-1),
                               (pose[:3] / self.voxel_size).astype(np.float32), vox, lab, count,
                               seen)
        if entries:
            self.counts.add(vox[:, :entries], lab[:entries], count[:entries])

    def _vote_geometry(self, K: np.ndarray, shape: Size, K_label: np.ndarray,
                       label_shape: Size) -> tuple:
        """Vote stride, the vote pixels' rays (x by column, y by row), the label pixel under
        each, and work arrays, for a depth and a label camera (kept: a sequence has one pair).

        Neighbouring pixels see the same voxel: every n-th one in each direction votes, i.e.
        the pixels of ``depth[::n, ::n]``, whose centres are the original ones'."""
        key = (K.tobytes(), shape, K_label.tobytes(), label_shape)
        if key not in self._work:
            stride = self.stride_for(K)
            votes = (-(-shape[0] // stride), -(-shape[1] // stride))
            K_votes = subsample_intrinsics(K, stride) if stride > 1 else K
            rays = pixel_rays(K_votes, votes)
            n = votes[0] * votes[1]
            work = (np.empty((3, n), np.int32), np.empty(n, np.uint8), np.empty(n + 1, np.int32),
                    np.full(VOTE_TABLE, -1, np.int32))
            # 32-bit indices: half the memory traffic of a pass that runs cache-cold
            to_label = pixel_correspondence(K_votes, votes, K_label, label_shape)
            self._work = {key: (stride, np.ascontiguousarray(rays[0, :, 0]),
                                np.ascontiguousarray(rays[:, 0, 1]), to_label.astype(np.int32),
                                work)}
        return self._work[key]

    def stride_for(self, K: np.ndarray) -> int:
        """Pixel stride of the class votes for a depth camera ``K`` (see ``label_stride``)."""
        if self.label_stride:
            return self.label_stride
        px_per_voxel = min(K[0, 0], K[1, 1]) * self.voxel_size / self.depth_max
        return max(1, int(px_per_voxel / LABEL_SAMPLES_AT_DEPTH_MAX))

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
        return evidence.mean_confidence(self.counts.voxels()[1], self.measurement_prob)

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


def _open3d_pose(extrinsic: np.ndarray) -> np.ndarray:
    """The camera-to-world pose as Open3D's kernels see it: inverted from ``extrinsic`` in
    float64 (rotation transposed, translation ``-(R' t)`` summed left to right), then float32."""
    R = extrinsic[:3, :3].T
    t = extrinsic[:3, 3]
    pose = np.empty((3, 4), np.float64)
    pose[:, :3] = R
    pose[:, 3] = -(R[:, 0] * t[0] + R[:, 1] * t[1] + R[:, 2] * t[2])
    return pose.astype(np.float32)


# -- compiled kernels of the per-frame hot path (one loop each instead of a dozen numpy passes)
@njit(cache=True, nogil=True)
def _masked_depth(depth: np.ndarray, lo: float, hi: float) -> tuple[np.ndarray, bool]:
    """``depth`` with readings outside ``[lo, hi]`` (and NaN) set to 0; whether any is left.
    (Branch-free: the loop vectorises.)"""
    src = depth.ravel()
    out = np.empty(src.size, np.float32)
    kept = 0
    for k in range(src.size):
        d = src[k]
        ok = (d >= lo) & (d <= hi)
        out[k] = d if ok else np.float32(0)
        kept += ok
    return out.reshape(depth.shape), kept > 0


@njit(cache=True, nogil=True)
def _frame_votes(depth: np.ndarray, stride: int, ray_x: np.ndarray, ray_y: np.ndarray,
                 to_label: np.ndarray, labels: np.ndarray, M: np.ndarray, vox: np.ndarray,
                 lab: np.ndarray, count: np.ndarray, seen: np.ndarray) -> int:
    """The class votes of a frame's vote pixels ``depth[::stride, ::stride]``, summed: each
    pixel votes for the NYU40 id under it (read in the flat ``labels`` at ``to_label``, -1 =
    outside) in its surface voxel ``round(M @ (z * ray, 1))`` (float32 operations in a fixed
    order); pixels without depth or label (0) vote for nothing. Entry ``e`` of the result is
    ``count[e]`` votes for ``lab[e]`` in voxel ``vox[:, e]``; returns the number of entries.
    (``count`` has one element more than there are vote pixels.)

    Summing is exact (counts are integers) and halves what the map's store has to look up:
    neighbouring pixels mostly see the same voxel. First runs along rows, then a small
    direct-mapped table of this frame's entries, ``seen`` (int32, a power of two long), merges
    repeats of a (voxel, label); a collision only leaves a repeat, which the store adds too.
    The passes are branch-free where they can be (runs are ~2 pixels long, a branch on "same
    run" would be mispredicted half the time)."""
    h, w = len(ray_y), len(ray_x)
    n = h * w
    m = M.ravel()
    # per pixel: label and voxel (into the result's arrays, compacted in place below)
    for i in range(h):
        row, ry, first = depth[i * stride], ray_y[i], i * w
        for j in range(w):
            k = first + j
            z = row[j * stride]
            at = to_label[k]
            label = labels[max(at, 0)]
            lab[k] = label if (at >= 0) & (z > 0) & (label <= NUM_CLASSES) else np.uint8(0)
            x = z * ray_x[j]
            y = z * ry
            vox[0, k] = np.int32(np.rint(x * m[0] + y * m[1] + z * m[2] + m[3]))
            vox[1, k] = np.int32(np.rint(x * m[4] + y * m[5] + z * m[6] + m[7]))
            vox[2, k] = np.int32(np.rint(x * m[8] + y * m[9] + z * m[10] + m[11]))
    # runs along rows: where a new label or voxel starts (into ``count``, n + 1 long, as work
    # space; the last start is the end)
    starts = count
    starts[0] = 0
    runs = 1
    for k in range(1, n):
        starts[runs] = k
        runs += ((lab[k] != lab[k - 1]) | (vox[0, k] != vox[0, k - 1])
                 | (vox[1, k] != vox[1, k - 1]) | (vox[2, k] != vox[2, k - 1]))
    # labelled runs to the front, merged by the table (entry e <= run q <= starts[q]: nothing
    # is overwritten before it is read)
    mask = len(seen) - 1
    entries = 0
    starts[runs] = n
    for q in range(runs):
        k = starts[q]
        size = starts[q + 1] - k
        v0, v1, v2, label = vox[0, k], vox[1, k], vox[2, k], lab[k]
        # the run as a new entry; kept unless it is unlabelled or merges into an older one
        vox[0, entries], vox[1, entries], vox[2, entries] = v0, v1, v2
        lab[entries] = label
        count[entries] = size
        slot = ((v0 * 73856093) ^ (v1 * 19349663) ^ (v2 * 83492791) ^ (label * 2654435761)) & mask
        seen_at = seen[slot]
        old = (seen_at >= 0) & (seen_at < entries)
        e = seen_at if old else entries
        same = old & (vox[0, e] == v0) & (vox[1, e] == v1) & (vox[2, e] == v2) & (lab[e] == label)
        count[e] += size * same  # a merge: the older entry takes the votes
        new = (label != 0) & (not same)
        seen[slot] = entries if new else seen_at
        entries += new
    return entries


@njit(cache=True, nogil=True)
def _touched_blocks(depth: np.ndarray, fx: float, fy: float, cx: float, cy: float,
                    pose: np.ndarray, trunc: float, depth_max: float, block_size: float,
                    dense_cells: int) -> np.ndarray:
    """The TSDF blocks a frame touches, as ``(N, 3)`` int32 block coordinates sorted by
    ``(z, y, x)``: for every ``TOUCH_STRIDE``-th pixel ``(u, v)`` in each direction with
    ``0 < d < depth_max``, the blocks of ``TOUCH_STEPS + 1`` evenly spaced points of the ray
    through ``(u, v)`` from ``max(d - trunc, 0)`` to ``min(d + trunc, depth_max)``. These are the
    blocks of Open3D's ``VoxelBlockGrid.compute_unique_block_coordinates`` (depth scale 1): the
    same float32 operations in the same order (``pose``: camera to world, 3x4, as Open3D
    holds it; ``block_size``: metres).

    The samples' blocks and their bounding box in branch-free loops over a row (they
    vectorise), then each sample marks its cell of the box: the box of one frame is small
    (~1k cells at 5 m); one of more than ``dense_cells`` cells is deduplicated by sorting."""
    h, w = depth.shape[0] // TOUCH_STRIDE, depth.shape[1] // TOUCH_STRIDE
    n = TOUCH_STEPS + 1
    xc = np.empty(w, np.float32)  # the rays' x at z = 1, by column
    for j in range(w):
        xc[j] = (np.float32(j * TOUCH_STRIDE) - cx) / fx
    steps = np.float32(TOUCH_STEPS)
    blocks = np.empty((3, h, n, w), np.int32)  # coordinate, row, sample, column
    ok = np.empty((h, w), np.uint8)  # the pixel has depth in range
    d = np.empty(w, np.float32)  # a row's depths, contiguous
    big = np.iinfo(np.int32).max
    lo = np.full(3, big, np.int64)
    hi = np.full(3, -big, np.int64)
    for i in range(h):
        yc = (np.float32(i * TOUCH_STRIDE) - cy) / fy
        line = depth[i * TOUCH_STRIDE]
        for j in range(w):
            d[j] = line[j * TOUCH_STRIDE]
        valid = ok[i]
        for j in range(w):
            valid[j] = (d[j] > 0) & (d[j] < depth_max)
        for c in range(3):  # a coordinate at a time: few enough arrays for the loop to vectorise
            o, r0, r1, r2 = pose[c, 3], pose[c, 0], pose[c, 1], pose[c, 2]
            out = blocks[c, i]
            for j in range(w):
                # the ray's direction: its point at z = 1 in the world, less the camera centre
                ray = (xc[j] * r0 + yc * r1 + r2 + o) - o
                t = max(d[j] - trunc, np.float32(0))
                t_step = (min(d[j] + trunc, depth_max) - t) / steps
                for s in range(n):
                    out[s, j] = np.int32(np.floor((o + t * ray) / block_size))
                    t += t_step
            low, high = lo[c], hi[c]
            for j in range(w):  # the samples run along the ray: the first and last bound them
                first, last = out[0, j], out[n - 1, j]
                low = min(low, min(first, last) if valid[j] else big)
                high = max(high, max(first, last) if valid[j] else -big)
            lo[c], hi[c] = low, high
    if hi[0] < lo[0]:
        return np.empty((0, 3), np.int32)
    ex, ey, ez = hi[0] - lo[0] + 1, hi[1] - lo[1] + 1, hi[2] - lo[2] + 1
    cells = ex * ey * ez
    cell = np.empty(h * n * w, np.int64)  # each sample's cell of the box; ``cells``: no depth
    k = 0
    for i in range(h):
        for s in range(n):
            for j in range(w):
                x = blocks[0, i, s, j] - lo[0]
                y = blocks[1, i, s, j] - lo[1]
                z = blocks[2, i, s, j] - lo[2]
                cell[k] = (z * ey + y) * ex + x if ok[i, j] else cells
                k += 1
    if cells <= dense_cells:
        seen = np.zeros(cells + 1, np.uint8)
        for k in range(len(cell)):
            seen[cell[k]] = 1
        touched = np.flatnonzero(seen[:cells])
    else:
        touched = np.unique(cell)
        touched = touched[touched < cells]
    out = np.empty((len(touched), 3), np.int32)
    for k in range(len(touched)):
        q = touched[k]
        out[k, 0] = q % ex + lo[0]
        out[k, 1] = q // ex % ey + lo[1]
        out[k, 2] = q // (ex * ey) + lo[2]
    return out
