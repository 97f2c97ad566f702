"""What the synthetic generator leaves beside each sequence it writes in ScanNet's layout: its
stats file. Read by the generator (a finished sequence is not made again) and by the ScanNet
reader (generated adaptation scenes stay out of a pre-training pool)."""

from __future__ import annotations

import json
from pathlib import Path

STATS_FILE = "synthetic.json"


def read_stats(scene_dir: str | Path) -> dict | None:
    """The generator's ``synthetic.json`` of a finished sequence, None if absent/unreadable."""
    try:
        return json.loads((Path(scene_dir) / STATS_FILE).read_text())
    except (OSError, ValueError):
        return None
