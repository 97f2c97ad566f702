"""The data set of a run, named by ``data.source``: a :class:`SceneReader`.

``data.source`` is a built-in reader's name (:data:`BUILTIN`: ``synthetic``, ``scannet``) or
``package.module:Reader``, a class of one's own that is called with the run's
:class:`~scenecl.benchmark.config.Config`. It is opened and checked before any job runs
(:func:`open_reader`); the splits, the frame cache, the mapping and ``scenecl pseudo-label``
read the data through it, one :class:`RGBDSequence` at a time.
"""

from __future__ import annotations

import inspect
from pathlib import Path
from typing import TYPE_CHECKING, Protocol

import numpy as np

from scenecl.benchmark.errors import ConfigError, UserError
from scenecl.benchmark.imports import import_attr

if TYPE_CHECKING:
    from scenecl.benchmark.config import Config

BUILTIN = {
    "synthetic": "scenecl.benchmark.data.synthetic.reader:SyntheticReader",
    "scannet": "scenecl.benchmark.data.scannet:ScanNetReader",
}
DOCS = "docs/extending/dataset.md"


class RGBDSequence(Protocol):
    """One posed RGB-D sequence of a scene: its frames with colour, depth, pose, intrinsics and
    labels (a ScanNet sequence folder ``scans/<scene>_NN``:
    :class:`~scenecl.benchmark.data.scannet.ScanNetScene`).

    Frame problems raise :class:`~scenecl.benchmark.errors.BadFrameError` naming the file (they
    stop the run, or skip the frame with ``data.on_bad_frame: skip``). The attributes may be
    properties. The last four methods have defaults: a class that subclasses this protocol
    inherits them."""

    id: str
    """What names the sequence in the splits and the frame cache (the built-in readers: its
    folder); :meth:`SceneReader.sequence` opens it again from this, in any process."""

    name: str
    """A short name for messages and per-sequence counts, e.g. ``scene0000_00``."""

    frames: list[str]
    """Every frame's name, in time order."""

    intrinsic_color: np.ndarray
    """3×3 float64 pinhole intrinsics of the colour images (and of the labels)."""

    intrinsic_depth: np.ndarray
    """3×3 float64 pinhole intrinsics of the depth images."""

    color_size: tuple[int, int]
    """(height, width) of the colour images and the labels."""

    has_labels: bool
    """Whether the frames have ground-truth labels (without, :meth:`label` is not called and
    the frames count as unlabelled)."""

    def pose(self, name: str) -> np.ndarray | None:
        """4×4 float64 camera-to-world pose, or None where it is invalid (the frame is left
        out)."""

    def color(self, name: str) -> np.ndarray:
        """H×W×3 uint8 RGB image."""

    def depth(self, name: str) -> np.ndarray:
        """h×w float32 depth in metres, 0 where missing."""

    def label(self, name: str) -> np.ndarray:
        """H×W uint8 NYU40 ids (1..40, 0 = unlabelled) at the colour resolution."""

    def files(self, name: str) -> list[Path]:
        """The files the frame is read from: the frame cache is keyed by their sizes and
        modification times, so edited data is decoded again ([] for data that never
        changes)."""

    def valid_frames(self) -> list[str]:
        """The frames with a valid pose, in time order: those the splits use."""
        return [n for n in self.frames if self.pose(n) is not None]

    def check_depth(self, name: str) -> None:
        """Fail now (:class:`~scenecl.benchmark.errors.BadFrameError`) if the frame's depth
        cannot be read: the frame cache does not keep depth, the mapping reads it later. The
        default reads it."""
        self.depth(name)

    def issues_of(self, names) -> dict[str, int]:
        """Counts of tolerated data problems in these frames, as read so far (the ScanNet
        reader: :data:`scenecl.benchmark.data.scannet.ISSUE_KEYS`); kept with the frames."""
        return {}

    def describe_issues(self, counts: dict[str, int] | None = None,
                        frames: int | None = None) -> str | None:
        """One line to warn about ``counts`` (of ``frames`` frames), None if there is nothing
        to warn about."""
        return None


class SceneReader(Protocol):
    """A data set of scenes, each a list of :class:`RGBDSequence`: what ``data.source`` names.

    It is called with the run's :class:`~scenecl.benchmark.config.Config` (``data.root``:
    where the data is) and must read nothing then: it is opened to be checked before the data
    is there. Scene ids are what ``data.scenes`` and ``data.pretrain_scenes`` list. A problem
    with the data is a :class:`~scenecl.benchmark.errors.UserError` whose message names the
    file and says what to do. :meth:`adaptation_only` has a default: a class that subclasses
    this protocol inherits it."""

    def prepare(self) -> None:
        """Make sure the data is there before a run starts: generate it (``synthetic``) or
        check it (``scannet``: ``<root>/scans``)."""

    def pool_scenes(self) -> list[str]:
        """The scene ids that may be pre-trained on, sorted: ``data.pretrain_scenes: rest``
        is those of them that are not in ``data.scenes``."""

    def sequences(self, scene: str) -> list[RGBDSequence]:
        """The scene's sequences, in order; a :class:`~scenecl.benchmark.errors.UserError` if
        it has none."""

    def sequence(self, id: str) -> RGBDSequence:
        """The sequence whose :attr:`RGBDSequence.id` is ``id``."""

    def adaptation_only(self, scene: str) -> bool:
        """Whether the scene is never pre-trained on, known from the config alone (the data
        may not be there yet): the synthetic benchmark's adaptation scenes, which carry its
        domain shift. Runs that adapt on a subset of these share one pre-training pool and
        network. The default: no scene is."""
        return False


def _members(protocol: type) -> list[str]:
    methods = [k for k, v in vars(protocol).items() if callable(v) and not k.startswith("_")]
    return [*protocol.__annotations__, *methods]


def missing_members(obj, protocol: type) -> list[str]:
    """The members of ``protocol`` that ``obj`` (an object, or a class) lacks."""
    cls = obj if isinstance(obj, type) else type(obj)
    return [m for m in _members(protocol) if not hasattr(cls, m) and not hasattr(obj, m)]


def open_reader(cfg: Config) -> SceneReader:
    """The reader ``data.source`` names, opened on ``cfg``: a module that does not import, or
    an attribute that is not a :class:`SceneReader` class taking the config, is a
    :class:`~scenecl.benchmark.errors.ConfigError` (one line)."""
    source = cfg.data.source
    target = BUILTIN.get(source, source)
    what = f"data.source {source!r}"
    factory = import_attr(target, what)
    if not isinstance(factory, type):
        raise ConfigError(f"{what}: {target} is not a class; name a SceneReader class "
                          f"(see {DOCS})")
    missing = missing_members(factory, SceneReader)
    if missing:
        raise ConfigError(f"{what}: {target} is not a SceneReader: it has no "
                          f"{', '.join(missing)} (see {DOCS})")
    try:
        inspect.signature(factory).bind(cfg)
    except TypeError:
        raise ConfigError(f"{what}: {target}(cfg) cannot be called with the config; its "
                          f"__init__ must take it (see {DOCS})") from None
    return factory(cfg)


def sequences_of(reader: SceneReader, scene: str, source: str) -> list[RGBDSequence]:
    """``reader.sequences(scene)``, each checked for the members of :class:`RGBDSequence`."""
    found = reader.sequences(scene)
    for seq in found:
        missing = missing_members(seq, RGBDSequence)
        if missing:
            raise UserError(f"data.source {source!r}: a sequence of scene {scene} "
                            f"({type(seq).__name__}) is not an RGBDSequence: it has no "
                            f"{', '.join(missing)} (see {DOCS})")
    return found
