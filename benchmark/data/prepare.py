"""Make sure the configured data set is on disk before a run starts."""

from __future__ import annotations

from pathlib import Path

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.synthetic.generate import generate_dataset
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.files import file_lock, reported_full
from scenecl.benchmark.home import project_path


def ensure_dataset(cfg: Config) -> Path:
    """Synthetic: generate what is missing (generation resumes scene by scene). ScanNet: check
    that the export is there."""
    root = project_path(cfg.data.root)
    if cfg.data.source == "synthetic":

        # runs started together generate it once; a full disk is one line naming the data
        with file_lock(root), reported_full(root):
            generate_dataset(cfg.synthetic, root)
    elif not (root / "scans").is_dir():
        raise UserError(
            f"no ScanNet export at {root} (expected {root}/scans/<scene>/...). "
            "Set data.root to your export; see README 'Real ScanNet'"
        )
    return root
