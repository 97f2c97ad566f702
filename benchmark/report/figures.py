"""Figures shared by runs and reports (matplotlib, headless)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scenecl.mapping.nyu40 import colorize


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def label_grid(
    images: np.ndarray, rows: dict[str, np.ndarray], path: str | Path, title: str | None = None
) -> Path:
    """The paper's qualitative grid: one column per frame, a row of colour images, then one row
    per label source (e.g. 1-Pred, 1-Pse, 2-Pred, GT) in the NYU40 palette, undefined black."""
    plt = _pyplot()
    n = len(images)
    names = ["RGB", *rows]
    h, w = np.asarray(images[0]).shape[:2]
    fig, axes = plt.subplots(
        len(names), n, figsize=(0.3 + 2.0 * n, (2.0 * h / w) * len(names) + 0.3), squeeze=False
    )
    # fixed margins: constrained layout costs seconds per figure
    fig.subplots_adjust(left=0.3 / (0.3 + 2.0 * n), right=0.995, bottom=0.01, wspace=0.03,
                        hspace=0.03, top=0.99 if not title else 0.93)
    for r, name in enumerate(names):
        for c in range(n):
            ax = axes[r, c]
            ax.imshow(images[c] if r == 0 else colorize(np.asarray(rows[name][c])))
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(name, fontsize=9)
    if title:
        fig.suptitle(title, fontsize=10)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
