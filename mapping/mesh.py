"""Triangle mesh of a semantic TSDF volume (:mod:`scenecl.mapping.volume`) with per-vertex classes.

Marching cubes is Open3D's ``extract_triangle_mesh``; it does not carry the class counts, so
each vertex, and each triangle's centroid (what a ray hit reads, see :mod:`scenecl.mapping.render`),
looks up the voxel nearest to it (``round(point / voxel_size)``), falling back to the
neighbouring voxels when that one never received a label.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import open3d as o3d

from scenecl.mapping import evidence
from scenecl.mapping.nyu40 import NUM_CLASSES, colorize

NO_EVIDENCE_GREY = 0.5


@dataclass
class SemanticEvidence:
    """Class evidence of a set of mesh elements (vertices or triangles): counts ``(N, 40)``
    uint16, most likely NYU40 id ``(N,)`` uint8 (0 = no evidence) and its probability
    ``(N,)`` float32 (0 where no evidence)."""

    counts: np.ndarray
    labels: np.ndarray
    confidence: np.ndarray
    measurement_prob: float
    _posterior: np.ndarray | None = field(default=None, repr=False)

    @classmethod
    def from_counts(cls, counts: np.ndarray, measurement_prob: float) -> SemanticEvidence:
        labels = evidence.argmax_label(counts)
        conf = evidence.confidence(counts, measurement_prob).astype(np.float32)
        conf[labels == 0] = 0.0
        return cls(counts, labels, conf, measurement_prob)

    @property
    def posterior(self) -> np.ndarray:
        """``(N, 40)`` float16 posterior over NYU40 ids 1..40 (all zeros: no evidence)."""
        if self._posterior is None:
            p = evidence.posterior(self.counts, self.measurement_prob).astype(np.float16)
            p[self.labels == 0] = 0
            self._posterior = p
        return self._posterior


@dataclass
class SemanticMesh:
    """Vertices ``(V, 3)`` float32 (m), triangles ``(T, 3)`` int32, and the class evidence of
    each vertex (colours the exported mesh) and each triangle (read by ray hits)."""

    vertices: np.ndarray
    triangles: np.ndarray
    vertex: SemanticEvidence
    triangle: SemanticEvidence
    voxel_size: float

    @property
    def labels(self) -> np.ndarray:
        """Per-vertex NYU40 ids."""
        return self.vertex.labels

    @property
    def confidence(self) -> np.ndarray:
        """Per-vertex confidence."""
        return self.vertex.confidence

    def __len__(self) -> int:
        return len(self.triangles)

    def to_open3d(self, colors: np.ndarray | None = None) -> o3d.geometry.TriangleMesh:
        """Legacy Open3D mesh, optionally with ``(V, 3)`` colours in [0, 1]."""
        m = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(self.vertices.astype(np.float64)),
            o3d.utility.Vector3iVector(self.triangles.astype(np.int32)),
        )
        if colors is not None:
            m.vertex_colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64))
        m.compute_vertex_normals()
        return m

    def label_colors(self) -> np.ndarray:
        """NYU40 palette colours in [0, 1]; no evidence is black (palette entry 0)."""
        return colorize(self.labels).astype(np.float64) / 255.0

    def confidence_colors(self) -> np.ndarray:
        """Confidence through matplotlib's viridis (1/40 → dark, 1 → yellow); grey: none."""
        return confidence_colors(self.confidence, self.labels > 0)

    def save(self, path: str | Path, colors: str = "labels") -> Path:
        """Write a binary PLY with vertex colours: ``colors`` = ``labels`` or ``confidence``."""
        if colors not in ("labels", "confidence"):
            raise ValueError(f"colors must be 'labels' or 'confidence', got {colors!r}")
        rgb = self.label_colors() if colors == "labels" else self.confidence_colors()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if not o3d.io.write_triangle_mesh(str(path), self.to_open3d(rgb), write_ascii=False):  # type: ignore[arg-type]
            raise OSError(f"could not write mesh {path}")
        return path


def confidence_colors(conf: np.ndarray, defined: np.ndarray | None = None) -> np.ndarray:
    """RGB in [0, 1] for confidences: viridis from 1/40 (dark) to 1 (yellow); grey where not
    ``defined``."""
    from matplotlib import colormaps  # imported here: only figures need it

    lo = 1.0 / NUM_CLASSES
    scaled = np.clip((np.asarray(conf, np.float64) - lo) / (1.0 - lo), 0.0, 1.0)
    rgb = colormaps["viridis"](scaled)[..., :3]
    if defined is not None:
        rgb[~defined] = NO_EVIDENCE_GREY
    return rgb


def _rings() -> list[np.ndarray]:
    """Offsets around a voxel grouped by distance: 6 faces, 12 edges, 8 corners."""
    off = np.stack(np.meshgrid(*[np.arange(-1, 2)] * 3, indexing="ij"), -1).reshape(-1, 3)
    dist = np.abs(off).sum(axis=1)
    return [off[dist == d].astype(np.int32) for d in (1, 2, 3)]


RINGS = _rings()


def nearest_counts(counts: evidence.ClassCounts, points: np.ndarray) -> np.ndarray:
    """``(N, 40)`` class counts of the voxel nearest to each point; where that voxel has no
    evidence, of the best-observed voxel among its face, then edge, then corner neighbours
    (oblique, distant surfaces get fewer depth samples than voxels)."""
    near = evidence.voxel_indices(points, counts.voxel_size)
    found = counts.lookup(near)
    missing = np.flatnonzero(found.max(axis=1) == 0)
    for ring in RINGS:
        if len(missing) == 0:
            break
        cand = np.stack([counts.lookup(near[:, missing] + o[:, None]) for o in ring])
        best = cand.sum(axis=2, dtype=np.int64).argmax(axis=0)
        found[missing] = cand[best, np.arange(len(missing))]
        missing = missing[found[missing].max(axis=1) == 0]
    return found


def mesh_from_grid(
    grid: o3d.t.geometry.VoxelBlockGrid,
    counts: evidence.ClassCounts,
    measurement_prob: float,
    weight_threshold: float,
) -> SemanticMesh:
    """Marching-cubes mesh of a TSDF ``grid`` with per-vertex and per-triangle class evidence
    from ``counts`` (same voxel size); voxels observed fewer than ``weight_threshold`` times
    are not meshed. :meth:`SemanticVolume.extract_mesh` is the usual entry point."""
    if grid.hashmap().size() > 0:
        # Open3D meshes voxels with weight > threshold; weights count observations (integers).
        mesh = grid.extract_triangle_mesh(weight_threshold=weight_threshold - 0.5).cpu()
        vertices = mesh.vertex.positions.numpy().astype(np.float32)
        triangles = mesh.triangle.indices.numpy().astype(np.int32)
    else:
        vertices, triangles = np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    centroids = vertices[triangles].mean(axis=1) if len(triangles) else vertices
    p = measurement_prob
    return SemanticMesh(
        vertices,
        triangles,
        SemanticEvidence.from_counts(nearest_counts(counts, vertices), p),
        SemanticEvidence.from_counts(nearest_counts(counts, centroids), p),
        counts.voxel_size,
    )
