"""A benchmark's frames at training resolution: each adaptation scene's adapt/test split and
the pre-training pool, decoded once into the frame cache and memoised per process."""

from __future__ import annotations

from dataclasses import dataclass

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.cache import FrameArrays, load_frames
from scenecl.benchmark.data.reader import SceneReader, open_reader
from scenecl.benchmark.data.splits import adaptation_split, pretrain_split
from scenecl.benchmark.home import project_path


@dataclass
class SceneFrames:
    """A scene's adaptation frames (the first 80% of each sequence) and test frames, and the
    reader of their sequences (None: frames made in memory, which cannot be mapped)."""

    scene: str
    adapt: FrameArrays
    test: FrameArrays
    reader: SceneReader | None = None


class FrameStore:
    """The frames of one config's data set; arrays are memory-mapped from the frame cache."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.reader = open_reader(cfg)
        self._scenes: dict[str, SceneFrames] = {}
        self._pretrain: dict[str, FrameArrays] = {}

    def _load(self, refs, desc: str) -> FrameArrays:
        d = self.cfg.data
        return load_frames(self.reader, refs, d.image_size, project_path(d.cache_dir),
                           d.on_bad_frame, desc)

    def scene(self, scene: str) -> SceneFrames:
        if scene not in self._scenes:
            adapt, test = adaptation_split(self.cfg, scene)
            self._scenes[scene] = SceneFrames(
                scene, self._load(adapt, f"{scene} adapt"), self._load(test, f"{scene} test"),
                self.reader,
            )
        return self._scenes[scene]

    def pretrain(self, split: str) -> FrameArrays:
        """``"train"`` (the replay memory's pool) or ``"test"`` (generalization)."""
        if split not in self._pretrain:
            train, test = pretrain_split(self.cfg)
            refs = {"train": train, "test": test}[split]
            self._pretrain[split] = self._load(refs, f"pre-training {split}")
        return self._pretrain[split]
