"""Semantic mapping: fuse per-frame labels in a TSDF volume, mesh it, ray-trace pseudo-labels.

No torch in here. Public API::

    from scenecl.mapping import SemanticVolume, PseudoLabelRenderer, apply_fallback, fuse_frames

    vol = SemanticVolume.from_config(cfg.mapping)            # or SemanticVolume(voxel_size=0.03)
    vol.integrate(depth, K_depth, pose_c2w, labels, K_label)  # per frame; False = skipped
    renderer = PseudoLabelRenderer(vol, min_confidence=0.0)   # meshes once, builds the BVH
    labels, conf = renderer.render(pose_c2w, K, (h, w))       # uint8 NYU40, float32
    soft = renderer.render_soft(pose_c2w, K, (h, w))          # (h, w, 40) float16
    final = apply_fallback(labels, prediction, "prediction")  # fill undefined pixels
    renderer.mesh.save("mesh.ply"); renderer.mesh.save("confidence.ply", colors="confidence")
"""

from __future__ import annotations

import importlib
from typing import Any

# Exports load on first use: ``scenecl.mapping.camera`` and ``.nyu40`` are plain numpy, and the
# config (hence every CLI command) imports them without paying for Open3D.
_EXPORTS = {
    "PseudoLabelRenderer": "render",
    "SemanticMesh": "mesh",
    "SemanticVolume": "volume",
    "apply_fallback": "render",
    "extract_mesh": "volume",
    "fuse_frames": "volume",
    "resize_labels": "camera",
    "scale_intrinsics": "camera",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
