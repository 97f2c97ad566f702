"""``data.source: synthetic``: the generated benchmark, read as ScanNet (it is written in
ScanNet's layout) and generated before a run where it is missing."""

from __future__ import annotations

from scenecl.benchmark.data.scannet import ScanNetReader
from scenecl.benchmark.data.synthetic.generate import adaptation_scene_ids, generate_dataset
from scenecl.benchmark.files import file_lock, reported_full


class SyntheticReader(ScanNetReader):
    """The generator's output under ``data.root``, made from the config's ``synthetic``
    section; a :class:`scenecl.benchmark.data.reader.SceneReader`."""

    def __init__(self, cfg):
        super().__init__(cfg)
        self.settings = cfg.synthetic

    def prepare(self) -> None:
        """Generate what is missing (generation resumes scene by scene)."""
        # runs started together generate it once; a full disk is one line naming the data
        with file_lock(self.root), reported_full(self.root):
            generate_dataset(self.settings, self.root)

    def adaptation_only(self, scene: str) -> bool:
        """The adaptation scenes of the config's ``synthetic`` section (generated yet or not)."""
        return scene in adaptation_scene_ids(self.settings)
