"""Per-voxel class evidence: sparse label counts and the posterior they imply.

Kimera Semantics updates a voxel's log-probabilities by ``log p`` for the measured class and
``log(1-p)`` for every other class. After ``n_c`` measurements of each class ``c`` that is
``P(c) ∝ (p / (1-p)) ** n_c``: a majority vote with ``p`` as temperature. We therefore store the
counts ``n_c`` (uint16) and derive posterior, confidence and entropy on demand.

Storage (:class:`ClassCounts`): only voxels that received a label get a row of 40 counts.
A hash table of 8x8x8-voxel blocks, compiled with the loops that use it, holds per block a
table of 512 slot numbers (0 = no evidence); slot ``s`` is row ``s`` of a growing
``(slots, 40)`` uint16 array, and of a ``(slots,)`` count of the frames that observed the voxel
(multi-view consistency). Memory is about 84 bytes per labelled voxel (counts and frame count)
plus 2 KiB per block, instead of 80 bytes for every voxel of the TSDF's truncation band.
"""

from __future__ import annotations

import numpy as np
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


def mean_confidence(counts: np.ndarray, measurement_prob: float) -> float:
    """Mean :func:`confidence` of ``(M, 40)`` counts (0 for none: an empty map)."""
    if len(counts) == 0:
        return 0.0
    return float(confidence(counts, measurement_prob).mean())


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
    """Sparse ``(voxel → 40 uint16 counts)`` store with vectorised add and lookup.

    Blocks are numbered in order of creation: row ``b`` of ``_keys`` (block coordinates) and of
    ``_table`` (the block's 512 slots); ``_index`` is an open-addressing hash table (linear
    probing, at most half full) from block coordinates to that number. All of it is compiled
    with the slot numbering, so a frame's votes find their rows in one loop.
    """

    def __init__(self, voxel_size: float, block_capacity: int = 1024, slot_capacity: int = 1 << 16):
        self.voxel_size = float(voxel_size)
        blocks = max(int(block_capacity), 16)
        self._keys = np.zeros((blocks, 3), np.int32)
        self._table = np.zeros((blocks, BLOCK_VOXELS), np.int32)
        self._index = np.full(1 << (2 * blocks - 1).bit_length(), -1, np.int32)
        self._blocks = 0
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
        return self._blocks

    def memory_bytes(self) -> int:
        """Bytes held: count rows and frame counts, block slot tables, keys and hash index
        (all as allocated). Per-frame work arrays are not part of the map."""
        return int(sum(a.nbytes for a in (self._counts, self._frames, self._table, self._keys,
                                          self._index)))

    def _reserve_slots(self, n: int) -> None:
        need = self._used + n
        if need > len(self._counts):
            cap = max(need, int(len(self._counts) * 1.5))
            for name in ("_counts", "_frames"):
                old = getattr(self, name)
                grown = np.zeros((cap, *old.shape[1:]), old.dtype)
                grown[: self._used] = old[: self._used]
                setattr(self, name, grown)

    def _slots(self, vox: np.ndarray, create: bool) -> np.ndarray:
        """Slot (intp) of each ``(3, N)`` voxel (0 = none); ``create`` gives new voxels fresh
        slots, numbered in order of first appearance."""
        vox = np.ascontiguousarray(vox, dtype=np.int32)  # one compiled variant of the kernel
        slots, self._keys, self._index, self._table, self._blocks, used = _voxel_slots(
            vox, self._keys, self._index, self._table, self._blocks, self._used, create
        )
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

    def _add_halving(self, slots: np.ndarray, labels: np.ndarray, weights: np.ndarray) -> None:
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
        return self._counts[self._slots(vox, create=False)]  # slot 0 is the all-zero row

    def voxels(self, with_frames: bool = False) -> tuple[np.ndarray, ...]:
        """All labelled voxels in the order of their first vote: integer coordinates
        ``(M, 3)`` and their counts ``(M, 40)``; ``with_frames``: also the number of frames
        that observed each ``(M,)``."""
        table = self._table[: self._blocks]
        block, local = np.nonzero(table)
        at = np.empty(len(block), np.intp)  # slot s - 1 → its place in the table
        at[table[block, local] - 1] = np.arange(len(block))
        block, local = block[at], local[at]
        m = BLOCK - 1
        offset = np.stack([local & m, (local >> BLOCK_SHIFT) & m, local >> (2 * BLOCK_SHIFT)], 1)
        coords = (self._keys[block] * BLOCK + offset).astype(np.int32)
        rows = slice(1, self._used)
        out = coords, self._counts[rows]
        return (*out, self._frames[rows]) if with_frames else out


# -- compiled kernels of the per-frame hot path --------------------------------------------
# A frame's tens of thousands of votes in one loop each, instead of a dozen numpy passes over
# them. ``nogil``: a thread beside a fusion keeps running.
@njit(cache=True, nogil=True, inline="always")
def _find_block(keys: np.ndarray, index: np.ndarray, x: int, y: int,
                z: int) -> tuple[int, int]:
    """Number of block ``(x, y, z)`` (-1 if absent) and its place in ``index`` (where it is,
    or the empty place where it would go)."""
    mask = len(index) - 1
    h = ((np.int64(x) * 73856093) ^ (np.int64(y) * 19349663) ^ (np.int64(z) * 83492791)) & mask
    while True:
        b = index[h]
        if b < 0 or (keys[b, 0] == x and keys[b, 1] == y and keys[b, 2] == z):
            return b, h
        h = (h + 1) & mask


@njit(cache=True, nogil=True)
def _voxel_slots(vox: np.ndarray, keys: np.ndarray, index: np.ndarray, table: np.ndarray,
                 blocks: int, used: int, create: bool
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int, int]:
    """Slots of ``(3, N)`` voxels (0 where the voxel has none); with ``create``, missing blocks
    are added and voxels without a slot get ``used``, ``used + 1``, ... in order. Returns the
    slots and the store's arrays (new ones where they grew), block count and ``used``."""
    m = BLOCK - 1
    n = vox.shape[1]
    slots = np.zeros(n, np.intp)
    b = -1
    last_x = last_y = last_z = 0
    for i in range(n):
        x, y, z = vox[0, i] >> BLOCK_SHIFT, vox[1, i] >> BLOCK_SHIFT, vox[2, i] >> BLOCK_SHIFT
        if i == 0 or x != last_x or y != last_y or z != last_z:  # votes come in runs of a block
            last_x, last_y, last_z = x, y, z
            b, h = _find_block(keys, index, x, y, z)
            if b < 0 and create:
                if blocks == len(keys):  # grow by half: a map adds blocks for many frames
                    cap = blocks + max(blocks // 2, 16)
                    grown_keys = np.zeros((cap, 3), np.int32)
                    grown_keys[:blocks] = keys[:blocks]
                    keys = grown_keys
                    grown_table = np.zeros((cap, BLOCK_VOXELS), np.int32)
                    grown_table[:blocks] = table[:blocks]
                    table = grown_table
                if 2 * (blocks + 1) > len(index):  # keep the index at most half full
                    index = np.full(2 * len(index), -1, np.int32)
                    for k in range(blocks):
                        _, at = _find_block(keys, index, keys[k, 0], keys[k, 1], keys[k, 2])
                        index[at] = k
                    _, h = _find_block(keys, index, x, y, z)
                keys[blocks, 0], keys[blocks, 1], keys[blocks, 2] = x, y, z
                index[h] = blocks
                b = blocks
                blocks += 1
        if b < 0:
            continue
        local = ((vox[2, i] & m) << BLOCK_SHIFT | (vox[1, i] & m)) << BLOCK_SHIFT | (vox[0, i] & m)
        s = table[b, local]
        if s == 0 and create:
            s = used
            table[b, local] = s
            used += 1
        slots[i] = s
    return slots, keys, index, table, blocks, used


@njit(cache=True, nogil=True)
def _add_votes(slots: np.ndarray, labels: np.ndarray, weights: np.ndarray, counts: np.ndarray,
               frames: np.ndarray, seen: np.ndarray, passed: np.ndarray) -> bool:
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
