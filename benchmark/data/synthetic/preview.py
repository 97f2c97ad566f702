"""``preview.png``: a grid of frames (colour, depth, NYU40 labels) from both domains.

Frames are read back through :class:`scenecl.benchmark.data.scannet.ScanNetScene`, so the preview
shows what every consumer of the data set sees.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scenecl.benchmark.data.scannet import ScanNetScene, read_label_map
from scenecl.mapping.nyu40 import colorize


def _pick(names: list[str], n: int) -> list[str]:
    if len(names) <= n:
        return names
    return [names[i] for i in np.linspace(0, len(names) - 1, n).round().astype(int)]


def write_preview(root: str | Path, pretrain: list[str], adaptation: list[str], shift,
                  rows: int = 3, path: str | Path | None = None) -> Path:
    """Rows of [colour | depth | labels] for pre-training rooms (left), adaptation (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    root = Path(root)
    lut = read_label_map(root / "scannetv2-labels.combined.tsv")
    groups = [("pre-training pool", _pick(pretrain, rows)),
              ("adaptation scenes", _pick(adaptation, rows))]
    n_rows = max(len(g[1]) for g in groups)
    fig, axes = plt.subplots(n_rows, 6, figsize=(18, 2.9 * n_rows), squeeze=False)
    for ax in axes.ravel():
        ax.axis("off")
    for g, (title, names) in enumerate(groups):
        for r, name in enumerate(names):
            scene = ScanNetScene(root / "scans" / name, label_map=lut)
            frames = scene.valid_frames()
            frame = scene.load(frames[len(frames) // 2])
            depth = np.ma.masked_equal(frame.depth, 0)
            cells = axes[r, 3 * g: 3 * g + 3]
            cells[0].imshow(frame.color)
            cells[1].imshow(depth, cmap="turbo", vmin=0.3, vmax=5.0)
            assert frame.label is not None  # the generator writes every frame's labels
            cells[2].imshow(colorize(frame.label))
            cells[0].set_title(f"{name} frame {frame.name}", fontsize=9)
            if r == 0:
                cells[1].set_title(f"{title}\ndepth (0.3-5 m, white = missing)", fontsize=10)
                cells[2].set_title("NYU40 labels", fontsize=9)
    fig.suptitle(f"adaptation shift: {shift.describe()}", fontsize=10)
    fig.tight_layout()
    out = Path(path) if path else root / "preview.png"
    fig.savefig(out, dpi=80)
    plt.close(fig)
    return out
