"""Figures shared by runs and reports (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scenecl.mapping.nyu40 import NAMES, PALETTE, colorize

LEGEND_COLUMN_IN = 1.6  # inches per column of the class legend
LEGEND_ROW_IN = 0.2


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def label_grid(
    images: np.ndarray, rows: dict[str, np.ndarray], path: str | Path, title: str | None = None
) -> Path:
    """The paper's qualitative grid: one column per frame, a row of colour images, then one row
    per label source (e.g. 1-Pred, 1-Pse, 2-Pred, GT) in the NYU40 palette, undefined black;
    below, a legend of the classes the label rows show."""
    from matplotlib.patches import Patch

    plt = _pyplot()
    n = len(images)
    names = ["RGB", *rows]
    h, w = np.asarray(images[0]).shape[:2]
    present = np.unique(np.concatenate([np.unique(np.asarray(r)) for r in rows.values()])) \
        if rows else np.array([], int)
    width = 0.3 + 2.0 * n
    columns = max(1, min(len(present), int(width // LEGEND_COLUMN_IN)))
    legend_in = (0.15 + LEGEND_ROW_IN * -(-len(present) // columns)) if len(present) else 0.0
    height = (2.0 * h / w) * len(names) + 0.3 + legend_in
    fig, axes = plt.subplots(len(names), n, figsize=(width, height), squeeze=False)
    # fixed margins: constrained layout costs seconds per figure
    fig.subplots_adjust(left=0.3 / width, right=0.995, bottom=(0.01 + legend_in) / height,
                        wspace=0.03, hspace=0.03,
                        top=1 - (0.01 if not title else 0.4) / height)
    for r, name in enumerate(names):
        for c in range(n):
            ax = axes[r, c]
            ax.imshow(images[c] if r == 0 else colorize(np.asarray(rows[name][c])))
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(name, fontsize=9)
    if len(present):
        handles = [Patch(facecolor=tuple(PALETTE[c] / 255), edgecolor="0.5", linewidth=0.3,
                         label="undefined" if c == 0 else NAMES[c]) for c in present]
        fig.legend(handles=handles, loc="lower left", bbox_to_anchor=(0.3 / width, 0.0),
                   ncol=columns, fontsize=7, frameon=False, handlelength=1.2,
                   columnspacing=1.0, borderaxespad=0.2)
    if title:
        fig.suptitle(title, fontsize=10, y=1 - 0.1 / height)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
