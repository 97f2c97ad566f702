"""Per-voxel class evidence: sparse label counts and the posterior they imply.

Kimera Semantics updates a voxel's log-probabilities by ``log p`` for the measured class and
``log(1-p)`` for every other class. After ``n_c`` measurements of each class ``c`` that is
``P(c) ∝ (p / (1-p)) ** n_c``: a majority vote with ``p`` as temperature. We therefore store the
counts ``n_c`` (uint16) and derive posterior, confidence and entropy on demand.

Storage (:class:`ClassCounts`): only voxels that received a label get a row of 40 counts.
An Open3D hash map keyed by 8x8x8-voxel blocks holds, per block, a table of 512 slot numbers
(0 = no evidence); slot ``s`` is row ``s`` of a growing ``(slots, 40)`` uint16 array, and of a
``(slots,)`` count of the frames that observed the voxel (multi-view consistency). Memory is
about 84 bytes per labelled voxel (counts and frame count) plus 2 KiB per block, instead of
80 bytes for every voxel of the TSDF's truncation band.
"""

from __future__ import annotations

import numpy as np
import open3d.core as o3c
from numba import njit

from scenecl.mapping.nyu40 import NUM_CLASSES

BLOCK = 8  # voxels per block side
BLOCK_SHIFT = 3
BLOCK_VOXELS = BLOCK**3
COUNT_MAX = np.iinfo(np.uint16).max


# -- posterior math (pure functions of counts) ----------------------------------------------
def _log_odds(measurement_prob: float) -> float:
    if not 0.5 < measurement_prob < 1.0:
        raise ValueError(f"measurement_prob must be in (0.5, 1), got {measurement_prob}")
    return float(np.log(measurement_prob / (1.0 - measurement_prob)))


def _shifted_logits(counts: np.ndarray, measurement_prob: float) -> np.ndarray:
    """``log r * (n_c - max n)`` in float32: <= 0, 0 at the winner (numerically safe)."""
    c = counts.astype(np.float32)
    c -= c.max(axis=-1, keepdims=True)
    c *= _log_odds(measurement_prob)
    return c


def posterior(counts: np.ndarray, measurement_prob: float) -> np.ndarray:
    """``(..., 40)`` class probabilities (float32) from ``(..., 40)`` counts."""
    p = np.exp(_shifted_logits(counts, measurement_prob))
    p /= p.sum(axis=-1, keepdims=True)
    return p


def confidence(counts: np.ndarray, measurement_prob: float) -> np.ndarray:
    """Probability of the most likely class: ``1 / sum_c r ** (n_c - max n)``."""
    return 1.0 / np.exp(_shifted_logits(counts, measurement_prob)).sum(axis=-1)


def entropy(counts: np.ndarray, measurement_prob: float) -> np.ndarray:
    """Posterior entropy in nats (log 40 for a voxel without evidence)."""
    logits = _shifted_logits(counts, measurement_prob)
    e = np.exp(logits)
    z = e.sum(axis=-1, keepdims=True)
    logp = logits - np.log(z)
    return -(e / z * logp).sum(axis=-1)


def majority_share(counts: np.ndarray) -> np.ndarray:
    """Per voxel, the share of its votes that went to its majority class (float32; NaN for a
    voxel without evidence): 1 = every view agreed."""
    total = counts.sum(axis=-1, dtype=np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        return counts.max(axis=-1).astype(np.float32) / total


def argmax_label(counts: np.ndarray) -> np.ndarray:
    """NYU40 id of the majority class (ties: lowest id); 0 where there is no evidence."""
    label = counts.argmax(axis=-1).astype(np.uint8) + 1
    label[counts.max(axis=-1) == 0] = 0
    return label


# -- sparse storage -------------------------------------------------------------------------
# Voxel coordinates travel coordinate-major, ``(3, N)`` int32: numpy is several times faster on
# three contiguous rows than on an ``(N, 3)`` array (reductions, matmul with tiny inner size).
def voxel_indices(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """``(3, N)`` int32 voxel coordinates of world points ``(N, 3)``: voxel ``g`` sits at
    ``g * voxel_size``, so a point belongs to ``round(p / voxel_size)``."""
    pts = np.asarray(points, dtype=np.float32).reshape(-1, 3).T * np.float32(1.0 / voxel_size)
    return np.rint(pts).astype(np.int32)


class ClassCounts:
    """Sparse ``(voxel → 40 uint16 counts)`` store with vectorised add and lookup."""

    def __init__(self, voxel_size: float, block_capacity: int = 1024, slot_capacity: int = 1 << 16):
        self.voxel_size = float(voxel_size)
        self._blocks = o3c.HashMap(
            max(int(block_capacity), 16), o3c.int32, (3,), o3c.int32, (BLOCK_VOXELS,),
            o3c.Device("CPU:0"),
        )
        self._counts = np.zeros((max(int(slot_capacity), 16), NUM_CLASSES), np.uint16)
        self._frames = np.zeros(len(self._counts), np.uint32)  # add calls (frames) per slot
        self._used = 1  # slot 0 means "no evidence"
        self._seen = np.zeros(0, bool)  # work array of add: slots already seen in the frame

    # -- bookkeeping ------------------------------------------------------------------------
    @property
    def voxel_count(self) -> int:
        """Voxels with at least one label."""
        return self._used - 1

    @property
    def block_count(self) -> int:
        return self._blocks.size()

    def memory_bytes(self) -> int:
        """Bytes held: count rows and frame counts (allocated), block slot tables and
        keys (hash capacity). Per-frame work arrays are not part of the map."""
        per_block = BLOCK_VOXELS * 4 + 3 * 4
        return int(self._counts.nbytes + self._frames.nbytes
                   + self._blocks.capacity() * per_block)

    def _slot_table(self) -> np.ndarray:
        # Re-fetched after each activation: the buffer moves when the hash map grows.
        return self._blocks.value_tensor().numpy().reshape(-1, BLOCK_VOXELS)

    def _reserve_slots(self, n: int) -> None:
        need = self._used + n
        if need > len(self._counts):
            cap = max(need, int(len(self._counts) * 1.5))
            for name in ("_counts", "_frames"):
                old = getattr(self, name)
                grown = np.zeros((cap, *old.shape[1:]), old.dtype)
                grown[: self._used] = old[: self._used]
                setattr(self, name, grown)

    # -- voxel → slot ---------------------------------------------------------------------
    @staticmethod
    def _group_blocks(vox: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distinct blocks ``(K, 3)`` of ``(3, N)`` voxels and each voxel's index into them,
        in the order of their cells in the voxels' bounding box of blocks (sort-free when that
        box is small, as it always is for one camera frame)."""
        dense, uniq, inverse = _dense_block_groups(vox, 4 * vox.shape[1] + 4096)
        if dense:
            return uniq, inverse
        blocks = (vox >> BLOCK_SHIFT).T
        uniq, inverse = np.unique(blocks, axis=0, return_inverse=True)
        return uniq.astype(np.int32), inverse.ravel().astype(np.intp)

    def _slots(self, vox: np.ndarray, create: bool) -> np.ndarray:
        """Slot (intp) of each ``(3, N)`` voxel (0 = none); ``create`` gives new voxels fresh
        slots, numbered in order of first appearance."""
        if vox.shape[1] == 0:
            return np.zeros(0, np.intp)
        vox = np.ascontiguousarray(vox, dtype=np.int32)  # one compiled variant of the kernels
        uniq, inverse = self._group_blocks(vox)
        keys = o3c.Tensor.from_numpy(uniq)
        buf, found = self._blocks.find(keys)
        buf, found = buf.numpy().astype(np.intp), found.numpy()
        if create and not found.all():
            # the new blocks, with empty slot tables; growing the map may move the others
            fresh, inserted = self._blocks.activate(o3c.Tensor.from_numpy(uniq[~found]))
            self._slot_table()[fresh.numpy()[inserted.numpy()]] = 0
            buf, found = self._blocks.find(keys)
            buf, found = buf.numpy().astype(np.intp), found.numpy()
        if not found.all():
            buf[~found] = -1
        table = self._slot_table()
        slots, used = _table_slots(vox, buf, inverse, table.reshape(-1), self._used, create)
        if used > self._used:
            self._reserve_slots(used - self._used)
            self._used = used
        return slots

    # -- public operations ------------------------------------------------------------------
    def add(self, vox: np.ndarray, labels: np.ndarray, weights: np.ndarray | None = None) -> None:
        """Count ``weights[i]`` (default 1) observations of NYU40 id ``labels[i]`` (1..40) in
        voxel ``vox[:, i]``. One call is one frame: each voxel it touches counts one more
        observing frame, however many pixels hit it.

        A voxel whose count would pass 65535 has all its counts halved first (keeps the
        majority; old evidence fades slightly, like a forgetting factor).
        """
        slots = self._slots(vox, create=True)
        if len(slots) == 0:
            return
        labels = np.asarray(labels)
        if labels.dtype.kind not in "iu":
            labels = labels.astype(np.intp)
        weights = (np.ones(len(slots), np.int64) if weights is None
                   else np.asarray(weights, dtype=np.int64))
        if len(self._seen) < self._used:
            self._seen = np.zeros(len(self._counts), bool)
        counts = self._counts.reshape(-1)
        passed = np.empty(len(slots), bool)
        if _add_votes(slots, labels, weights, counts, self._frames, self._seen, passed):
            # Counts passed 65535 (and wrapped): the votes of their voxels are taken back
            # (uint16 arithmetic wraps, so that is exact) and added with halving.
            again = np.flatnonzero(np.isin(slots, slots[passed]))
            slots, labels, weights = slots.take(again), labels.take(again), weights.take(again)
            np.subtract.at(counts, slots * NUM_CLASSES + labels - 1, weights.astype(np.uint16))
            self._add_halving(slots, labels, weights)

    def _add_halving(self, slots, labels, weights) -> None:
        """Full-histogram update of the voxels of ``slots``, halving rows that would overflow."""
        rows, inverse = np.unique(slots, return_inverse=True)
        hist = np.bincount(
            inverse * NUM_CLASSES + labels - 1, weights=weights,
            minlength=len(rows) * NUM_CLASSES,
        ).reshape(len(rows), NUM_CLASSES)
        new = self._counts[rows] + hist.astype(np.int64)
        over = new.max(axis=1) > COUNT_MAX
        while over.any():
            new[over] = (new[over] + 1) // 2
            over = new.max(axis=1) > COUNT_MAX
        self._counts[rows] = new

    def lookup(self, vox: np.ndarray) -> np.ndarray:
        """``(N, 40)`` uint16 counts of ``(3, N)`` integer voxels (zeros where unknown)."""
        slots = self._slots(np.asarray(vox, np.int32), create=False)
        return self._counts[slots]  # slot 0 is the all-zero row

    def voxels(self, with_frames: bool = False) -> tuple[np.ndarray, ...]:
        """All labelled voxels: integer coordinates ``(M, 3)`` and their counts ``(M, 40)``;
        ``with_frames``: also the number of frames that observed each ``(M,)``."""
        active = self._blocks.active_buf_indices().numpy().astype(np.int64)
        keys = self._blocks.key_tensor().numpy()[active]
        table = self._slot_table()[active]
        b, loc = np.nonzero(table)
        m = BLOCK - 1
        local = np.stack([loc & m, (loc >> BLOCK_SHIFT) & m, loc >> (2 * BLOCK_SHIFT)], axis=1)
        coords = keys[b] * BLOCK + local
        slots = table[b, loc]
        out = coords.astype(np.int32), self._counts[slots]
        return (*out, self._frames[slots]) if with_frames else out


# -- compiled kernels of the per-frame hot path --------------------------------------------
# A frame's tens of thousands of votes in one loop each, instead of a dozen numpy passes over
# them. ``nogil``: a thread beside a fusion keeps running.
@njit(cache=True, nogil=True)
def _dense_block_groups(vox, max_cells):
    """:meth:`ClassCounts._group_blocks` through a dense box of block cells; False (and empty
    arrays) if the box has more than ``max_cells`` cells."""
    n = vox.shape[1]
    lo = np.empty(3, np.int64)
    hi = np.empty(3, np.int64)
    for c in range(3):
        lo[c] = hi[c] = vox[c, 0] >> BLOCK_SHIFT
    for i in range(1, n):
        for c in range(3):
            b = vox[c, i] >> BLOCK_SHIFT
            lo[c] = min(lo[c], b)
            hi[c] = max(hi[c], b)
    ex, ey = hi[0] - lo[0] + 1, hi[1] - lo[1] + 1
    ncell = ex * ey * (hi[2] - lo[2] + 1)
    if ncell > max_cells:
        return False, np.empty((0, 3), np.int32), np.empty(0, np.intp)
    cell = np.empty(n, np.intp)
    group = np.full(ncell, -1, np.intp)
    for i in range(n):
        x = (vox[0, i] >> BLOCK_SHIFT) - lo[0]
        y = (vox[1, i] >> BLOCK_SHIFT) - lo[1]
        z = (vox[2, i] >> BLOCK_SHIFT) - lo[2]
        cell[i] = (z * ey + y) * ex + x
        group[cell[i]] = 0
    k = 0
    for q in range(ncell):  # groups numbered in cell order
        if group[q] == 0:
            group[q] = k
            k += 1
    uniq = np.empty((k, 3), np.int32)
    for q in range(ncell):
        g = group[q]
        if g >= 0:
            uniq[g, 0] = q % ex + lo[0]
            uniq[g, 1] = (q // ex) % ey + lo[1]
            uniq[g, 2] = q // (ex * ey) + lo[2]
    inverse = np.empty(n, np.intp)
    for i in range(n):
        inverse[i] = group[cell[i]]
    return True, uniq, inverse


@njit(cache=True, nogil=True)
def _table_slots(vox, buf, inverse, table, used, create):
    """Slots of voxels in blocks ``buf[inverse]`` (-1: no block, slot 0); with ``create``,
    voxels without one get ``used``, ``used + 1``, ... Returns the slots and the new ``used``."""
    m = BLOCK - 1
    slots = np.zeros(vox.shape[1], np.intp)
    for i in range(vox.shape[1]):
        b = buf[inverse[i]]
        if b < 0:
            continue
        local = ((vox[2, i] & m) << BLOCK_SHIFT | (vox[1, i] & m)) << BLOCK_SHIFT | (vox[0, i] & m)
        at = b * BLOCK_VOXELS + local
        s = table[at]
        if s == 0 and create:
            s = used
            table[at] = s
            used += 1
        slots[i] = s
    return slots, used


@njit(cache=True, nogil=True)
def _add_votes(slots, labels, weights, counts, frames, seen, passed):
    """``weights[i]`` votes for NYU40 id ``labels[i]`` in row ``slots[i]`` of the flat uint16
    ``counts``, and one observing frame per voxel (``seen``: all False before and after).
    ``passed[i]``: that add took a count past 65535 (it wrapped); True if any did."""
    over = False
    for i in range(len(slots)):
        s = slots[i]
        frames[s] += 0 if seen[s] else 1
        seen[s] = True
        at = s * NUM_CLASSES + labels[i] - 1
        c = counts[at] + weights[i]
        passed[i] = c > COUNT_MAX
        over |= c > COUNT_MAX
        counts[at] = c
    for i in range(len(slots)):
        seen[slots[i]] = False
    return over
