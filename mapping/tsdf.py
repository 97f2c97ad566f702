"""The built-in mapping backend (``mapping.backend: tsdf``): the semantic TSDF as a
:class:`~scenecl.mapping.backend.LabelMapper`.

Fusion is :class:`~scenecl.mapping.volume.SemanticVolume` (TSDF + per-voxel class counts);
``finish`` meshes it and builds the ray caster that every ``render`` reuses
(:class:`~scenecl.mapping.render.PseudoLabelRenderer`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from scenecl.mapping.mesh import SemanticMesh
from scenecl.mapping.render import PseudoLabelRenderer
from scenecl.mapping.volume import SemanticVolume


class TsdfMapper:
    """Semantic TSDF fusion, ray-cast pseudo-labels; has class evidence (voxels) and a mesh.

    Reads the ``mapping`` section's TSDF options (:meth:`SemanticVolume.from_config`) and
    ``min_confidence`` (rendered pixels less certain are undefined).
    """

    def __init__(self, mapping: Any):
        self.volume = SemanticVolume.from_config(mapping)
        self.min_confidence = mapping.min_confidence
        self._renderer: PseudoLabelRenderer | None = None

    def integrate(self, depth: np.ndarray, depth_intrinsic: np.ndarray, pose: np.ndarray,
                  labels: np.ndarray, label_intrinsic: np.ndarray) -> bool:
        return self.volume.integrate(depth, depth_intrinsic, pose, labels, label_intrinsic)

    def finish(self) -> None:
        self._renderer = PseudoLabelRenderer(self.volume, min_confidence=self.min_confidence)

    @property
    def renderer(self) -> PseudoLabelRenderer:
        if self._renderer is None:
            raise RuntimeError("TsdfMapper: call finish() after the last integrate()")
        return self._renderer

    def render(self, pose: np.ndarray, intrinsic: np.ndarray,
               size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        return self.renderer.render(pose, intrinsic, size)

    def memory_bytes(self) -> int:
        return self.volume.memory_bytes()

    def class_evidence(self) -> tuple[np.ndarray, np.ndarray]:
        _, counts, views = self.volume.labelled_voxels(with_frames=True)
        return counts, views

    def mesh(self) -> SemanticMesh:
        return self.renderer.mesh
