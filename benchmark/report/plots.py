"""Report figures (matplotlib, headless): per-scene bars, the sequential heatmap, and the
figures that need arrays (qualitative grid, multi-view consistency).

Precomputed arrays can be left in ``runs/<run>/figures_data/`` as ``.npz`` files:

- ``qualitative_<scene>.npz``: ``images`` (N, H, W, 3) uint8 RGB, ``gt`` and one (N, H, W)
  array of NYU40 ids (0 = undefined) per label row, named by what it is:
  ``<kind>:<strategy>:<round>`` (``pred:pretrained:0`` is 1-Pred, ``pse:ground_truth:0``
  GT-Pse); rows are drawn in the paper's order;
- ``consistency_<scene>.npz``: ``conf:<strategy>:<round>``, 1-D voxel confidences (the voxel's
  maximum class posterior, in [0, 1]) of the map fused from that network's predictions, and
  optionally ``view:<strategy>:<round>``, its rendered confidence at one adaptation pose.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pandas as pd

from scenecl.benchmark.errors import UserError
from scenecl.benchmark.pipeline.measurement import PRED, PSE
from scenecl.benchmark.report.figures import _pyplot, label_grid
from scenecl.benchmark.report.names import UPPER_BOUND, display_name
from scenecl.benchmark.report.tables import METRICS, ResultTable

if TYPE_CHECKING:
    from matplotlib.artist import Artist

QUALITATIVE_ORDER = ("1-Pred", "1-Pse", "2-Pred", "2-Pse", "3-Pred", "GT-Pse", "GT")
HIGH_CONFIDENCE = 0.9
SCENES_PER_ROW = 6  # bar groups (scenes and AVG) per row of panels


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    _pyplot().close(fig)
    return path


def method_colors(methods: list[str], palette: str = "tab20") -> dict[str, tuple]:
    """A stable colour per method (``palette``: tab20 for bars, tab10 for lines), GT-Pse in
    grey."""
    plt = _pyplot()
    cmap = plt.get_cmap(palette)
    colors = {m: cmap(i % cmap.N) for i, m in enumerate(m for m in methods if m != UPPER_BOUND)}
    colors[UPPER_BOUND] = (0.75, 0.75, 0.75, 1.0)
    return colors


def bar_chart(table: ResultTable, metric: str, path: str | Path) -> Path:
    """Grouped bars per scene (and AVG), one panel per block; error bars = std over seeds.
    Pseudo-labels are hatched. More than :data:`SCENES_PER_ROW` groups wrap onto further rows
    of panels, so that a benchmark of many scenes stays a readable width."""
    plt = _pyplot()
    blocks = [b for b in table.blocks if table.methods(b)]
    all_methods = list(dict.fromkeys(m for b in blocks for m in table.methods(b)))
    colors = method_colors(all_methods)
    widths = [max(len(table.methods(b)), 1) for b in blocks]
    chunks = [table.rows[i:i + SCENES_PER_ROW]
              for i in range(0, len(table.rows), SCENES_PER_ROW)] or [[]]
    per_row = max(len(c) for c in chunks)
    fig, axes = plt.subplots(
        len(chunks), len(blocks), figsize=(2.0 + 0.16 * per_row * sum(widths),
                                           0.6 + 3.0 * len(chunks)),
        squeeze=False, width_ratios=widths, layout="constrained", sharey=True,
    )  # fmt: skip
    for row, chunk in zip(axes, chunks, strict=True):
        x = np.arange(len(chunk))
        for ax, b in zip(row, blocks, strict=True):
            methods = table.methods(b)
            w = 0.8 / len(methods)
            for k, m in enumerate(methods):
                cells = [table.cell(metric, b, m, r) for r in chunk]
                mean = np.array([c[0] if c else np.nan for c in cells])
                std = np.array([c[1] if c else np.nan for c in cells])
                ax.bar(  # error bars only where several seeds give a std
                    x - 0.4 + (k + 0.5) * w, mean, w,
                    yerr=np.nan_to_num(std) if np.isfinite(std).any() else None, capsize=1.5,
                    color=colors[m], label=table.header(m), edgecolor="white", linewidth=0.3,
                    hatch="///" if table.is_pse(m) else None, error_kw={"linewidth": 0.6},
                )  # fmt: skip
            ax.set_xticks(x, chunk, rotation=30 if per_row > 4 else 0, fontsize=8)
            if len(chunks) > 1:  # a shorter last row keeps the bars' width
                ax.set_xlim(-0.5, per_row - 0.5)
            ax.grid(axis="y", alpha=0.3)
            ax.set_axisbelow(True)
        row[0].set_ylabel(f"{METRICS[metric]} (%)")
    for ax, b in zip(axes[0], blocks, strict=True):
        ax.set_title(b.name, fontsize=10)
    handles: dict[str, Artist] = {}
    labels: dict[str, str] = {}
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
            labels.setdefault(lab, lab)
    fig.legend(
        handles.values(), labels.values(), loc="outside lower center", ncol=min(len(labels), 7),
        fontsize=7, frameon=False,
    )  # fmt: skip
    fig.suptitle(f"{table.title}: {METRICS[metric]} per scene", fontsize=10)
    return _save(fig, path)


def sequential_heatmap(
    matrices: dict[str, pd.DataFrame], path: str | Path, label: str, title: str | None = None
) -> Path:
    """One heatmap per strategy: training step (rows) × evaluated scene (columns), values in
    percent written in the cells."""
    plt = _pyplot()
    n = len(matrices)
    first = next(iter(matrices.values()))
    fig, axes = plt.subplots(
        1, n, figsize=(1.2 + 0.75 * first.shape[1] * n, 1.2 + 0.5 * first.shape[0]),
        squeeze=False, layout="constrained",
    )  # fmt: skip
    vals = np.concatenate([np.asarray(R, float).ravel() for R in matrices.values()])
    vmin, vmax = np.nanmin(vals), np.nanmax(vals)
    for ax, (name, R) in zip(axes[0], matrices.items(), strict=True):
        a = np.asarray(R, float)
        im = ax.imshow(a, cmap="viridis", vmin=vmin, vmax=vmax, aspect="auto")
        for (i, j), v in np.ndenumerate(a):
            if np.isfinite(v):
                light = v < vmin + 0.6 * (vmax - vmin)
                ax.text(j, i, f"{v:.1f}", ha="center", va="center", fontsize=7,
                        color="white" if light else "black")  # fmt: skip
        ax.set_xticks(range(a.shape[1]), list(R.columns), rotation=45, ha="right", fontsize=7)
        ax.set_yticks(range(a.shape[0]), list(R.index), fontsize=7)
        ax.set_xlabel("evaluated scene", fontsize=8)
        ax.set_title(name, fontsize=9)
    axes[0, 0].set_ylabel("training step: scene", fontsize=8)
    fig.colorbar(im, ax=axes[0].tolist(), shrink=0.8, label=label)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def curves(lines: dict[str, pd.DataFrame], path: str | Path, xlabel: str, ylabel: str,
           title: str | None = None, caption: str | None = None,
           limits: tuple[float, float] = (0.0, 100.0)) -> Path:
    """One line per method (``lines``: method → columns ``x``, ``mean``, ``lo``, ``hi``), in a
    band from ``lo`` to ``hi`` where they are finite, drawn within the metric's ``limits`` (an
    interval over few units reaches past them); ``caption`` under the axes."""
    import textwrap

    from matplotlib.ticker import MaxNLocator

    plt = _pyplot()
    colors = method_colors(list(lines), "tab10")
    fig, ax = plt.subplots(figsize=(7.5, 4.4), layout="constrained")
    for m, d in lines.items():
        x, lo, hi = (d[c].to_numpy(float) for c in ("x", "lo", "hi"))
        ax.plot(x, d["mean"], marker="o", markersize=3, linewidth=1.5, color=colors[m], label=m)
        band = np.isfinite(lo) & np.isfinite(hi)
        if band.any():
            ax.fill_between(x[band], np.clip(lo[band], *limits), np.clip(hi[band], *limits),
                            color=colors[m], alpha=0.15, linewidth=0)
    ax.set_ylim(*limits)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel(xlabel, fontsize=9)
    ax.set_ylabel(ylabel, fontsize=9)
    ax.grid(alpha=0.3)
    fig.legend(loc="outside right upper", fontsize=8, frameon=False)
    if title:
        ax.set_title(title, fontsize=10)
    if caption:  # a figure label, so that the layout makes room for it
        fig.supxlabel(textwrap.fill(caption, 120), fontsize=7, ha="left", x=0.01)
    return _save(fig, path)


# -- figures from arrays -------------------------------------------------------------------------


def qualitative_figure(
    images: np.ndarray, rows: dict[str, np.ndarray], path: str | Path, title: str | None = None
) -> Path:
    """The paper's qualitative grid (Fig. scannet_matrix): RGB frames, then one row of NYU40
    label images per source."""
    images = np.asarray(images)
    if images.ndim != 4 or images.shape[-1] != 3:
        raise ValueError(f"images must be (N, H, W, 3) RGB; got shape {images.shape}")
    for name, lab in rows.items():
        if np.shape(lab)[:1] != images.shape[:1] or np.ndim(lab) != 3:
            raise ValueError(
                f"label row {name!r} must be (N, H, W) with N = {len(images)}; got {np.shape(lab)}"
            )
    return label_grid(images, rows, path, title=title)


def _confidence(values, name: str) -> np.ndarray:
    c = np.asarray(values, float).ravel()
    c = c[np.isfinite(c)]
    if c.size == 0 or c.min() < 0 or c.max() > 1:
        raise ValueError(f"{name} must be voxel confidences in [0, 1]; got {c.size} values")
    return c


def consistency_figure(maps: dict[str, np.ndarray], path: str | Path,
                       mesh_views: dict[str, np.ndarray] | None = None,
                       title: str | None = None) -> Path:
    """Multi-view consistency (Fig. scannet_certainty): the voxel confidences of maps fused from
    different networks' predictions (``maps``: label → confidences, e.g. 1-Pred and 2-Pred).
    Voxels whose fused predictions disagree have low confidence, so a shift to the right is a
    gain in consistency. ``mesh_views``: label → (H, W) rendered confidence or (H, W, 3) image,
    drawn above the histogram."""
    plt = _pyplot()
    confs = {name: _confidence(c, f"confidences of {name}") for name, c in maps.items()}
    if not confs:
        raise ValueError("no voxel confidences to draw")
    views = list((mesh_views or {}).items())
    if views:
        fig = plt.figure(figsize=(7.5, 6.2), layout="constrained")
        grid = fig.add_gridspec(2, len(views), height_ratios=[1.2, 1])
        view_axes = []
        for k, (name, img) in enumerate(views):
            ax = fig.add_subplot(grid[0, k])
            img = np.asarray(img)
            img = img.astype(float) if img.ndim == 2 else img  # 2D: rendered confidence
            im = ax.imshow(img, cmap="viridis", vmin=0.0, vmax=1.0)
            ax.set_title(f"{name} map", fontsize=9)
            ax.axis("off")
            view_axes.append(ax)
        if img.ndim == 2:
            fig.colorbar(im, ax=view_axes, shrink=0.8, label="rendered confidence\n(0: not mapped)")
        ax = fig.add_subplot(grid[1, :])
    else:
        fig, ax = plt.subplots(figsize=(6.5, 3.4), layout="constrained")
    bins = np.linspace(0, 1, 41)
    colors = plt.get_cmap("tab10")
    for k, (name, c) in enumerate(confs.items()):
        color = "tab:orange" if k == 0 else colors((k + 1) % 10)
        # outlines, not filled bars: three translucent fills blend into one colour
        ax.hist(c, bins=bins, weights=np.full(c.size, 100.0 / c.size), histtype="step",
                linewidth=1.4, color=color,
                label=f"{name}: mean {c.mean():.3f}, {c.size:,} voxels")  # fmt: skip
        ax.axvline(c.mean(), color=color, linestyle="--", linewidth=1)
    ax.set_xlabel("voxel confidence (max class posterior)")
    ax.set_ylabel("voxels (%)")
    ax.legend(fontsize=8, loc="upper center", framealpha=0.9, edgecolor="none")
    head = f"{title}: " if title else ""
    means = " → ".join(f"{c.mean():.3f} ({n})" for n, c in confs.items())
    highs = " → ".join(f"{100 * (c >= HIGH_CONFIDENCE).mean():.1f}%" for c in confs.values())
    ax.set_title(f"{head}mean confidence {means}\nvoxels ≥ {HIGH_CONFIDENCE}: {highs}",
                 fontsize=9)
    return _save(fig, path)


def _named_arrays(z, prefix: str) -> dict[str, np.ndarray]:
    """Arrays ``<prefix>:<strategy>:<round>`` of figure data, by display name, ordered by
    round (the runner names arrays by what they measure: ``pred:replay:1``)."""
    found = []
    for key in z.files:
        kind, _, rest = key.partition(":")
        strategy, _, round = rest.rpartition(":")
        if kind == prefix and round.isdigit():
            kind_of = {"conf": PRED, "view": PRED}.get(prefix, prefix)  # the fused network
            found.append((int(round), display_name(strategy, int(round), kind_of), key))
    return {name: z[key] for _, name, key in sorted(found)}


def figures_from_data(folder: str | Path, out: str | Path) -> list[Path]:
    """Draw every ``qualitative_*.npz`` / ``consistency_*.npz`` in ``folder`` into ``out``."""
    folder, out = Path(folder), Path(out)
    made = []
    for f in sorted(folder.glob("qualitative_*.npz")):
        with np.load(f) as z:
            if "images" not in z.files:
                raise UserError(f"{f}: needs an 'images' array (N, H, W, 3) next to label rows")
            rows = _named_arrays(z, PRED) | _named_arrays(z, PSE)
            if "gt" in z.files:
                rows["GT"] = z["gt"]
            names = [k for k in QUALITATIVE_ORDER if k in rows]
            names += sorted(k for k in rows if k not in names)
            try:
                made.append(qualitative_figure(
                    z["images"], {k: rows[k] for k in names}, out / f"{f.stem}.png",
                    title=f.stem.removeprefix("qualitative_"),
                ))  # fmt: skip
            except ValueError as e:
                raise UserError(f"{f}: {e}") from None
    for f in sorted(folder.glob("consistency_*.npz")):
        with np.load(f) as z:
            maps, views = _named_arrays(z, "conf"), _named_arrays(z, "view")
            if not maps:
                raise UserError(f"{f}: no voxel confidences (arrays conf:<strategy>:<round>)")
            try:
                made.append(consistency_figure(
                    maps, out / f"{f.stem}.png", mesh_views=views or None,
                    title=f.stem.removeprefix("consistency_"),
                ))  # fmt: skip
            except ValueError as e:
                raise UserError(f"{f}: {e}") from None
    return made
