"""Per-voxel class evidence: sparse label counts and the posterior they imply.

Kimera Semantics updates a voxel's log-probabilities by ``log p`` for the measured class and
``log(1-p)`` for every other class. After ``n_c`` measurements of each class ``c`` that is
``P(c) ∝ (p / (1-p)) ** n_c``: a majority vote with ``p`` as temperature. We therefore store the
counts ``n_c`` (uint16) and derive posterior, confidence and entropy on demand.

Storage (:class:`ClassCounts`): only voxels that received a label get a row of 40 counts.
An Open3D hash map keyed by 8x8x8-voxel blocks holds, per block, a table of 512 slot numbers
(0 = no evidence); slot ``s`` is row ``s`` of a growing ``(slots, 40)`` uint16 array, and of a
``(slots,)`` count of the frames that observed the voxel (multi-view consistency). Memory is
about 92 bytes per labelled voxel (counts, frame count and an 8-byte vote total) plus 2 KiB
per block, instead of 80 bytes for every voxel of the TSDF's truncation band.
"""

from __future__ import annotations

import numpy as np
import open3d.core as o3c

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
        self._total = np.zeros(len(self._counts), np.int64)  # votes per slot (overflow check)
        self._used = 1  # slot 0 means "no evidence"

    # -- bookkeeping ------------------------------------------------------------------------
    @property
    def voxel_count(self) -> int:
        """Voxels with at least one label."""
        return self._used - 1

    @property
    def block_count(self) -> int:
        return self._blocks.size()

    def memory_bytes(self) -> int:
        """Bytes held: count rows, frame counts and vote totals (allocated), block slot tables and
        keys (hash capacity). Per-frame work arrays are not part of the map."""
        per_block = BLOCK_VOXELS * 4 + 3 * 4
        return int(self._counts.nbytes + self._frames.nbytes + self._total.nbytes
                   + self._blocks.capacity() * per_block)

    def _slot_table(self) -> np.ndarray:
        # Re-fetched after each activation: the buffer moves when the hash map grows.
        return self._blocks.value_tensor().numpy().reshape(-1, BLOCK_VOXELS)

    def _reserve_slots(self, n: int) -> None:
        need = self._used + n
        if need > len(self._counts):
            cap = max(need, int(len(self._counts) * 1.5))
            for name in ("_counts", "_frames", "_total"):
                old = getattr(self, name)
                grown = np.zeros((cap, *old.shape[1:]), old.dtype)
                grown[: self._used] = old[: self._used]
                setattr(self, name, grown)

    # -- voxel → slot ---------------------------------------------------------------------
    @staticmethod
    def _group_blocks(vox: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Distinct blocks ``(K, 3)`` of ``(3, N)`` voxels and each voxel's index into them.
        Sort-free when the blocks fit a small dense box (always so for one camera frame)."""
        bx, by, bz = (vox[i] >> BLOCK_SHIFT for i in range(3))
        lo = np.array([bx.min(), by.min(), bz.min()], np.intp)
        ext = np.array([bx.max(), by.max(), bz.max()], np.intp) - lo + 1
        ncell = int(ext.prod())
        if ncell > 4 * len(bx) + 4096:
            uniq, inverse = np.unique(np.stack([bx, by, bz], 1), axis=0, return_inverse=True)
            return uniq.astype(np.int32), inverse.ravel().astype(np.intp)
        cell = (bz - lo[2]).astype(np.intp)
        cell *= ext[1]
        cell += by - lo[1]
        cell *= ext[0]
        cell += bx - lo[0]
        occupied = np.zeros(ncell, bool)
        occupied[cell] = True
        cells = np.flatnonzero(occupied)
        dense = np.empty(ncell, np.intp)
        dense[cells] = np.arange(len(cells))
        uniq = np.empty((len(cells), 3), np.int32)
        uniq[:, 0] = cells % ext[0] + lo[0]
        uniq[:, 1] = (cells // ext[0]) % ext[1] + lo[1]
        uniq[:, 2] = cells // (ext[0] * ext[1]) + lo[2]
        return uniq, dense.take(cell)

    @staticmethod
    def _local(vox: np.ndarray) -> np.ndarray:
        m = BLOCK - 1
        return (vox[0] & m) | ((vox[1] & m) << BLOCK_SHIFT) | ((vox[2] & m) << (2 * BLOCK_SHIFT))

    def _slots(self, vox: np.ndarray, create: bool) -> np.ndarray:
        """Slot (intp) of each ``(3, N)`` voxel (0 = none); ``create`` gives new voxels fresh
        slots. (Hot path: ``take`` with intp indices is several times faster than ``a[idx]``.)"""
        if vox.shape[1] == 0:
            return np.zeros(0, np.intp)
        uniq, inverse = self._group_blocks(vox)
        keys = o3c.Tensor.from_numpy(uniq)
        if create:
            # activate reports buffer indices only for keys it inserted: find gives all.
            fresh_buf, fresh = self._blocks.activate(keys)
            fresh_buf = fresh_buf.numpy()[fresh.numpy()]
            buf = self._blocks.find(keys)[0].numpy().astype(np.intp)
            table = self._slot_table()
            table[fresh_buf] = 0
        else:
            buf, found = self._blocks.find(keys)
            buf, found = buf.numpy().astype(np.intp), found.numpy()
            buf[~found] = 0
            table = self._slot_table()
        table = table.reshape(-1)
        if len(table) == 0:
            return np.zeros(vox.shape[1], np.intp)
        flat = buf.take(inverse)
        flat *= BLOCK_VOXELS
        flat += self._local(vox)
        slots = table.take(flat).astype(np.intp)
        if not create:
            if not found.all():
                slots[~found.take(inverse)] = 0
            return slots
        new = np.flatnonzero(slots == 0)
        if len(new):
            uniq_flat, inv = np.unique(flat.take(new), return_inverse=True)
            ids = np.arange(self._used, self._used + len(uniq_flat), dtype=np.intp)
            self._reserve_slots(len(uniq_flat))
            self._used += len(uniq_flat)
            table[uniq_flat] = ids
            slots[new] = ids.take(inv)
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
        labels = np.asarray(labels).astype(np.intp, copy=False)
        weights = (np.ones(len(slots), np.int64) if weights is None
                   else np.asarray(weights).astype(np.int64))
        self._frames[slots] += 1  # a repeated index is written once: one per touched voxel
        # Unbuffered scatter-adds (no grouping by voxel): the vote total first, so that only
        # voxels whose total passes 65535, the only ones a count can overflow in, need care.
        np.add.at(self._total, slots, weights)
        at = slots * NUM_CLASSES + labels - 1
        if self._total[: self._used].max() > COUNT_MAX:
            big = self._total.take(slots) > COUNT_MAX
            if big.any():
                self._add_halving(slots[big], labels[big], weights[big])
                easy = np.flatnonzero(~big)
                at, weights = at.take(easy), weights.take(easy)
        np.add.at(self._counts.reshape(-1), at, weights.astype(np.uint16))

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
        self._total[rows] = new.sum(axis=1)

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
