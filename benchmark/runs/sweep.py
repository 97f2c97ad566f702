"""``scenecl sweep``: when does 3D fusion help? The benchmark under several domain shifts.

Each setting names strengths of the shift factors (:mod:`scenecl.benchmark.data.synthetic.shift`)
and is an ordinary run (``shift-<setting>``, its own data root) of the base config with
fine-tuning and replay for one round, with every seed. The settings render the same rooms along
the same paths: the pre-training pool is shared (hard-linked) and so is the pre-trained network.
A rerun resumes every run; the report is rewritten at the end.

Per setting, the report (``results/<base>-shift-sweep/``) gives the map diagnostics and the
paired gains, each with its 95% CI (paired t-interval over scenes, the unit; a scene's seeds are
averaged first): 1-Pse − 1-Pred on the adaptation and the test
frames, 2-Pred − 1-Pred, and replay − fine-tuning on generalization (2-Pred − 2-FT); and a
figure of the gains against the share of the network's errors that the map corrects.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np
import pandas as pd

from scenecl.benchmark.config import Config, load_config
from scenecl.benchmark.data.synthetic.generate import FIRST_PRETRAIN_SCENE
from scenecl.benchmark.report.sources import read_csv
from scenecl.benchmark.report.stats import t_interval
from scenecl.benchmark.report.tables import check_metrics, markdown_table

log = logging.getLogger(__name__)

FACTORS = ("materials", "illumination", "view_dependent", "sensor", "viewpoint", "clutter")
# setting → factor strengths (unnamed factors 0); None = the base config's own shift
SETTINGS: dict[str, dict[str, float] | None] = {
    "materials": {"materials": 0.3},
    "view": {"view_dependent": 1.0, "sensor": 1.0, "viewpoint": 1.0},
    "both": {"materials": 0.3, "view_dependent": 1.0, "sensor": 1.0, "viewpoint": 1.0},
    "default": None,
}
STRATEGIES = "[finetune,replay]"


def setting_config(path, overrides: list[str], setting: str, seeds: list[int]) -> Config:
    """The base config with the setting's shift, its own run name and data root, and the
    sweep's strategies (one round each), seeds and results folder unless ``overrides`` say
    otherwise (``adapt.strategies=[]``: the maps' diagnostics and 1-Pse only)."""
    base = load_config(path, overrides)
    factors = SETTINGS[setting]
    shift = [] if factors is None else [
        f"synthetic.shift.{k}={factors.get(k, 0.0)}" for k in FACTORS]
    root = base.data.root if factors is None else f"{base.data.root}-shift-{setting}"
    sweep = [f"adapt.strategies={STRATEGIES}", "adapt.rounds=1", f"seeds={list(seeds)}",
             f"results_dir={Path(base.results_dir) / sweep_name(base)}"]
    return load_config(path, [*sweep, *overrides, *shift, f"name=shift-{setting}",
                              f"data.root={root}"])


def sweep_name(cfg: Config) -> str:
    return f"{cfg.name}-shift-sweep"


def link_pool(src: Path, dst: Path) -> None:
    """Hard-link (else copy) the pre-training pool's sequences of ``src`` into ``dst``: the same
    settings give the same bytes, so the generator skips them instead of rendering them again."""

    for seq in sorted((src / "scans").glob("scene*_*")):
        if int(seq.name[5:9]) < FIRST_PRETRAIN_SCENE or (dst / "scans" / seq.name).exists():
            continue
        tmp = dst / ".partial" / seq.name
        shutil.rmtree(tmp, ignore_errors=True)
        try:
            shutil.copytree(seq, tmp, copy_function=os.link)
        except OSError:  # another file system
            shutil.rmtree(tmp, ignore_errors=True)
            shutil.copytree(seq, tmp)
        tmp.rename(dst / "scans" / seq.name)


def share_pool(roots: list[Path], dst: Path) -> None:
    """Link into ``dst`` the pool of every other root in ``roots`` that has data: the first
    setting of a sweep renders the pool, the others (the default's base data set too) link it."""
    for src in dict.fromkeys(roots):
        if src != dst and (src / "scans").is_dir():
            (dst / "scans").mkdir(parents=True, exist_ok=True)
            link_pool(src, dst)


# -- report ---------------------------------------------------------------------------------
GAINS = (  # (label, A, B, block, stream of the metrics rows when not in the table)
    ("1-Pse − 1-Pred, adaptation frames", "1-Pse", "1-Pred", "adapt"),
    ("1-Pse − 1-Pred, test frames", "1-Pse", "1-Pred", "test"),
    ("2-Pred − 1-Pred, test frames", "2-Pred", "1-Pred", "test"),
    ("2-Pred − 2-FT, generalization", "2-Pred", "2-FT", "pretrain_test"),
)
DIAGNOSTICS = ("corrected", "broken", "majority_share", "multi_view_share", "mapped_share")


def _paired(df: pd.DataFrame, a: str, b: str, stream: str) -> np.ndarray:
    """Per scene, accuracy of A − B in points, averaged over the scene's seeds (the scene is the
    unit: its seeds are not replicates)."""
    s = df[(df["stream"] == stream) & df["method"].isin([a, b])]
    if stream == "test":
        s = s[s["eval_scene"] == s["scene"]]
    wide = s.pivot_table(index=["scene", "seed"], columns="method", values="accuracy",
                         aggfunc="mean")
    if a not in wide or b not in wide:
        return np.zeros(0)
    per_scene = wide[[a, b]].dropna().groupby(level="scene").mean()
    return 100.0 * (per_scene[a] - per_scene[b]).to_numpy(float)


def summarise(metrics: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """One row per setting: diagnostics of the pre-trained network's map (1-Pse) and the gains
    with their 95% CIs."""

    rows = []
    for setting, raw in metrics.items():
        df = check_metrics(raw, f"{setting}/metrics.csv")
        row: dict = {"setting": setting}
        pse = df[(df["method"] == "1-Pse") & (df["stream"] == "adapt")]
        test_pse = df[(df["method"] == "1-Pse") & (df["stream"] == "test")]
        for k in DIAGNOSTICS:
            src = test_pse if k == "mapped_share" else pse
            if k in src:
                row[k] = 100.0 * pd.to_numeric(src[k], errors="coerce").mean()
        pred = df[(df["method"] == "1-Pred") & (df["stream"] == "test")]
        row["1-Pred test"] = 100.0 * pred["accuracy"].mean()
        for label, a, b, stream in GAINS:
            d = _paired(df, a, b, stream)
            lo, hi = t_interval(d)
            row |= {label: d.mean() if len(d) else np.nan, f"{label} CI low": lo,
                    f"{label} CI high": hi, f"{label} n": len(d)}
        rows.append(row)
    return pd.DataFrame(rows)


def to_markdown(summary: pd.DataFrame) -> str:

    def pct(v):
        return "—" if pd.isna(v) else f"{v:.1f}"

    diag_header = ["Setting", "1-Pred test acc.", "corrected", "broken", "majority share",
                   "≥3-frame voxels", "mapped test pixels"]
    diag = [[r["setting"], pct(r["1-Pred test"]), *(pct(r.get(k)) for k in DIAGNOSTICS)]
            for _, r in summary.iterrows()]
    gain_header = ["Setting", *(g[0] for g in GAINS)]
    gains = [[r["setting"], *(
        "—" if pd.isna(r[g[0]]) else
        f"{r[g[0]]:+.2f} [{r[f'{g[0]} CI low']:+.2f}, {r[f'{g[0]} CI high']:+.2f}] "
        f"(n={int(r[f'{g[0]} n'])})" for g in GAINS)] for _, r in summary.iterrows()]
    return (
        "# Shift sweep: when does 3D fusion help?\n\n"
        "Map diagnostics of the pre-trained network's map (1-Pse), in %: *corrected* = share "
        "of the network's wrong pixels on the adaptation frames that the pseudo-labels get "
        "right, *broken* = share of its right pixels they get wrong, *majority share* = mean "
        "share of a voxel's votes for its winning class, *≥3-frame voxels* = share of labelled "
        "voxels seen from at least 3 frames, *mapped test pixels* = share of test-frame pixels "
        "that hit a labelled surface of the map.\n\n"
        + markdown_table(diag_header, diag, "lrrrrrr")
        + "\nGains in accuracy points, mean [95% CI] over n scenes (unit: the scene; a "
        "scene's seeds are averaged first; paired t-interval).\n\n"
        + markdown_table(gain_header, gains, "l" + "r" * len(GAINS))
    )


def gains_figure(summary: pd.DataFrame, path: Path) -> Path:
    """Each gain (with its CI) against the share of errors the map corrects, one point per
    setting."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(GAINS), figsize=(4.2 * len(GAINS), 3.6), sharex=True)
    x = summary["corrected"].to_numpy(float) if "corrected" in summary else np.full(
        len(summary), np.nan)
    for ax, (label, *_rest) in zip(axes, GAINS, strict=True):
        y = summary[label].to_numpy(float)
        err = np.abs(np.stack([y - summary[f"{label} CI low"], summary[f"{label} CI high"] - y]))
        ax.errorbar(x, y, yerr=err, fmt="o", capsize=4)
        for xi, yi, name in zip(x, y, summary["setting"], strict=True):
            ax.annotate(name, (xi, yi), textcoords="offset points", xytext=(6, 4), fontsize=9)
        ax.axhline(0, color="grey", lw=0.8)
        ax.set_title(label, fontsize=10)
        ax.set_xlabel("network errors the map corrects (%)")
    axes[0].set_ylabel("accuracy gain (points)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_sweep_report(results: Path, runs: dict[str, Path]) -> list[Path]:

    metrics = {s: read_csv(folder / "metrics.csv", f"{folder}/metrics.csv")
               for s, folder in runs.items()}
    summary = summarise(metrics)
    results.mkdir(parents=True, exist_ok=True)
    out = [results / "sweep.csv", results / "sweep.md", results / "sweep_gains.png"]
    summary.to_csv(out[0], index=False, float_format="%.4f")
    out[1].write_text(to_markdown(summary))
    gains_figure(summary, out[2])
    return out


