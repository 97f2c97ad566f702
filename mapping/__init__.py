"""Semantic mapping: fuse per-frame labels in a TSDF volume, mesh it, ray-trace pseudo-labels.

No torch in here. Public API::

    from mapping import SemanticVolume, PseudoLabelRenderer, apply_fallback, fuse_frames

    vol = SemanticVolume.from_config(cfg.mapping)            # or SemanticVolume(voxel_size=0.03)
    vol.integrate(depth, K_depth, pose_c2w, labels, K_label)  # per frame; False = skipped
    renderer = PseudoLabelRenderer(vol, min_confidence=0.0)   # meshes once, builds the BVH
    labels, conf = renderer.render(pose_c2w, K, (h, w))       # uint8 NYU40, float32
    soft = renderer.render_soft(pose_c2w, K, (h, w))          # (h, w, 40) float16
    final = apply_fallback(labels, prediction, "prediction")  # fill undefined pixels
    renderer.mesh.save("mesh.ply"); renderer.mesh.save("confidence.ply", colors="confidence")
"""

from mapping.camera import scale_intrinsics
from mapping.mesh import SemanticMesh, extract_mesh
from mapping.render import PseudoLabelRenderer, apply_fallback, resize_labels
from mapping.volume import SemanticVolume, fuse_frames

__all__ = [
    "PseudoLabelRenderer",
    "SemanticMesh",
    "SemanticVolume",
    "apply_fallback",
    "extract_mesh",
    "fuse_frames",
    "resize_labels",
    "scale_intrinsics",
]
