"""The mapping backend seam: what the pipeline asks of a 3D semantic map, and how
``mapping.backend`` names one.

A backend is a class ``Backend(mapping)``, built from the config's ``mapping`` section
(:class:`~scenecl.benchmark.config.MappingConfig`), one per sequence. It is a
:class:`LabelMapper`: the pipeline integrates the sequence's frames, calls ``finish`` once, then
renders labels for any number of poses. Two capabilities are optional, and the pipeline asks for
them with ``isinstance``: :class:`HasClassEvidence` (per-element class votes: the map's
diagnostics and the consistency figure) and :class:`HasMesh` (``scenecl pseudo-label`` writes
``mesh.ply`` and ``confidence.ply``).

``mapping.backend: tsdf`` (the default) is the Open3D semantic TSDF,
:class:`scenecl.mapping.tsdf.TsdfMapper`; ``package.module:Class`` is a backend of one's own.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

import numpy as np

from scenecl.benchmark.errors import ConfigError
from scenecl.benchmark.imports import import_attr
from scenecl.mapping.nyu40 import NUM_CLASSES

if TYPE_CHECKING:
    from scenecl.mapping.mesh import SemanticMesh

BUILTIN = {"tsdf": "scenecl.mapping.tsdf:TsdfMapper"}
GUIDE = "docs/extending/mapping.md"


@runtime_checkable
class LabelMapper(Protocol):
    """A 3D semantic map of one sequence: fuse per-frame labels, render labels for poses.

    Built as ``Backend(mapping)`` from the config's ``mapping`` section. Poses are 4×4
    camera-to-world matrices, intrinsics 3×3 or 4×4 pinhole matrices, sizes ``(height, width)``,
    labels uint8 NYU40 ids with 0 = unlabelled.
    """

    def integrate(self, depth: np.ndarray, depth_intrinsic: np.ndarray, pose: np.ndarray,
                  labels: np.ndarray, label_intrinsic: np.ndarray) -> bool:
        """Fuse one frame: ``depth`` ``(h, w)`` float32 metres (0 = missing), seen with
        ``depth_intrinsic`` from camera-to-world ``pose``, and the frame's labels (their own
        resolution, ``label_intrinsic``, the same pose).

        :returns: False if the frame added nothing (no valid depth, an invalid pose): it is
            reported as skipped.
        """
        ...

    def finish(self) -> None:
        """Called once, after the last :meth:`integrate` and before the first :meth:`render`:
        build what rendering needs (the TSDF meshes itself and builds its ray caster here)."""
        ...

    def render(self, pose: np.ndarray, intrinsic: np.ndarray,
               size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """The map seen from camera-to-world ``pose`` through ``intrinsic`` at ``size``.

        :returns: ``(labels, confidence)``, both ``size``: uint8 NYU40 ids (0 = undefined:
            the pipeline's fallback fills them) and float32 confidence in [0, 1] of each
            label (0 where undefined).
        """
        ...

    def memory_bytes(self) -> int:
        """Bytes the map holds (reported as the map's size)."""
        ...


@runtime_checkable
class HasClassEvidence(Protocol):
    """Optional: a map made of elements (voxels, points) that count class votes."""

    def class_evidence(self) -> tuple[np.ndarray, np.ndarray]:
        """``(counts, views)`` of every labelled element: votes per NYU40 id ``(M, 40)`` and the
        number of frames that voted in each ``(M,)``. Their confidence under Kimera's
        ``mapping.measurement_prob``, the majority share and the multi-view share are the map's
        diagnostics; without this capability they are empty, and there is no consistency
        figure."""
        ...


@runtime_checkable
class HasMesh(Protocol):
    """Optional: a map that can be meshed, for ``scenecl pseudo-label``'s ``mesh.ply`` and
    ``confidence.ply``."""

    def mesh(self) -> SemanticMesh:
        """The map's mesh with per-vertex class evidence (after :meth:`LabelMapper.finish`)."""
        ...


REQUIRED = tuple(n for n, v in vars(LabelMapper).items() if callable(v) and not n.startswith("_"))


def class_evidence(mapper: LabelMapper) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`HasClassEvidence.class_evidence` of ``mapper``; none (empty arrays) for a backend
    without that capability."""
    if isinstance(mapper, HasClassEvidence):
        return mapper.class_evidence()
    return np.zeros((0, NUM_CLASSES), np.uint16), np.zeros(0, np.int64)



def mapper_class(name: str) -> type:
    """The backend class ``mapping.backend`` names (a built-in name or ``package.module:Class``),
    checked to have the :class:`LabelMapper` methods; else a one-line :class:`ConfigError`."""
    key = f"mapping.backend {name!r}"
    target = BUILTIN.get(name, name)
    module, _, attr = target.partition(":")
    if not (module and attr):
        raise ConfigError(f"{key}: unknown backend; use {', '.join(BUILTIN)} (built in) or "
                          f"'package.module:Class' for your own (see {GUIDE})")
    cls = import_attr(target, key)
    if not isinstance(cls, type):
        raise ConfigError(f"{key}: {attr} is not a class; a backend is a LabelMapper class "
                          f"(methods {', '.join(REQUIRED)}; see {GUIDE})")
    missing = [m for m in REQUIRED if not callable(getattr(cls, m, None))]
    if missing:
        raise ConfigError(f"{key}: {attr} is not a LabelMapper: it lacks "
                          f"{', '.join(missing)} (see {GUIDE})")
    return cls


def check_backend(name: str) -> None:
    """Fail early (a one-line :class:`ConfigError`) unless ``mapping.backend`` names a usable
    backend. The built-in ones are not imported here: Open3D takes seconds to load."""
    if name not in BUILTIN:
        mapper_class(name)


def build_mapper(mapping: Any) -> LabelMapper:
    """A new, empty map of the backend ``mapping.backend`` names, built from ``mapping``."""
    return mapper_class(mapping.backend)(mapping)
