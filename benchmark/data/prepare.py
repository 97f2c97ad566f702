"""Make sure the configured data set is on disk before a run starts."""

from __future__ import annotations

from pathlib import Path

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.reader import open_reader
from scenecl.benchmark.home import project_path


def ensure_dataset(cfg: Config) -> Path:
    """The reader of ``data.source`` prepares its data: the synthetic one generates what is
    missing (generation resumes scene by scene), the ScanNet one checks that the export is
    there."""
    open_reader(cfg).prepare()
    return project_path(cfg.data.root)
