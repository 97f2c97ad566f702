"""``scenecl sweep``: when does 3D fusion help? The benchmark at several strengths of the shift.

The six shift factors (:mod:`scenecl.benchmark.data.synthetic.shift`) form three groups
(:data:`GROUPS`), by the errors they cause: ``consistent`` (materials, illumination, clutter:
every view errs alike, so fusing views cannot fix it), ``appearance`` (view_dependent, sensor:
errors that differ between views) and ``viewpoint`` (close-ups, partial views, low and high
cameras). One group at a time is set to each of :data:`LEVELS` of its full strength (a factor's
value is the level × its full strength, materials 0.3 and the others 1), the other groups held at
the frozen default's 0.5, so every setting keeps a real domain gap. Level 0.5 of every group is
the default itself, one run: ten settings, ``default`` and ``<group>-<level>``. A control
(:data:`CONTROLS`), ``revisit-0``, is the default with no revisit: each sequence walks outwards
to its end instead of back over its mapped views for its last quarter (other paths: paired scene
by scene), so the test frames look at views the map has seen less often.

Each setting is an ordinary run (``shift-<setting>``, its own data root; the default shares the
base config's) of the base config with fine-tuning and replay for one round, with every seed.
The settings share the rooms (but for their clutter), the seeds, the pre-training pool
(hard-linked) and so the pre-trained networks. The camera paths are planned around the furniture
and clutter and walked with the viewpoint factor's heights and sweeps, so a setting shares the
default's paths unless it changes viewpoint or clutter (``PATH_FACTORS`` of
:mod:`~scenecl.benchmark.data.synthetic.shift`): ``appearance`` is paired with the default frame
by frame, ``consistent`` and ``viewpoint`` scene by scene only. A rerun resumes every run; the
report is rewritten at the end.

The report (``results/<base>-shift-sweep/``), the scene as the unit (a scene's seeds averaged
first), each mean [95% paired t-interval] over scenes: per setting, the domain gap (as
:mod:`.calibration` measures it), the map's diagnostics and the gains 1-Pse − 1-Pred on the
adaptation and the test frames, 2-Pred − 1-Pred on the test frames and replay − fine-tuning on
generalization (2-Pred − 2-FT); per other setting, each gain's difference to the default's,
paired by scene, with an exact sign-flip p and Holm's correction over that table; and figures of
the gains and the gap against the strength.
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
from scenecl.benchmark.data.synthetic.shift import DEFAULT_LEVEL, FACTORS, FULL, PATH_FACTORS
from scenecl.benchmark.report.sources import read_csv
from scenecl.benchmark.report.stats import holm, scene_pairs, sign_flip_p, t_interval
from scenecl.benchmark.report.tables import (
    ADAPTATION,
    GENERALIZATION,
    PSEUDO_LABELS,
    build_table,
    check_metrics,
    markdown_table,
)
from scenecl.benchmark.runs.calibration import domain_gap

log = logging.getLogger(__name__)

GROUPS = {  # swept together, by the kind of errors they cause
    "consistent": ("materials", "illumination", "clutter"),
    "appearance": ("view_dependent", "sensor"),
    "viewpoint": ("viewpoint",),
}
LEVELS = (0.25, 0.5, 0.75, 1.0)  # shares of each factor's full strength
DEFAULT = "default"
# setting → (its group, level); the default is every group's DEFAULT_LEVEL
SETTINGS: dict[str, tuple[str | None, float]] = {DEFAULT: (None, DEFAULT_LEVEL)} | {
    f"{group}-{level}": (group, level)
    for group in GROUPS for level in LEVELS if level != DEFAULT_LEVEL
}  # fmt: skip
# controls: the default's shift with a realism factor of the data at another value (setting →
# (config key, value)); ``revisit`` changes the paths, so they pair scene by scene
CONTROLS: dict[str, tuple[str, float]] = {"revisit-0": ("synthetic.revisit", 0.0)}
STRATEGIES = "[finetune,replay]"


def pairing(group: str) -> str:
    """How the group's settings pair with the default: frame by frame where they share its
    camera paths, else scene by scene only."""
    return "scene by scene" if PATH_FACTORS & set(GROUPS[group]) else "frame by frame"


def setting_factors(setting: str) -> dict[str, float]:
    """The setting's factor strengths: its group's at its level, the others at the default's,
    each × the factor's full strength."""
    group, level = SETTINGS.get(setting, (None, DEFAULT_LEVEL))  # a control: the default's
    swept = GROUPS[group] if group else ()
    return {f: round((level if f in swept else DEFAULT_LEVEL) * FULL[f], 6) for f in FACTORS}


def setting_config(path, overrides: list[str], setting: str, seeds: list[int]) -> Config:
    """The base config with the setting's shift, its own run name and data root (the base's
    where the shift is the base's own), and the sweep's strategies (one round each), seeds and
    results folder unless ``overrides`` say otherwise (``adapt.strategies=[]``: the maps'
    diagnostics and 1-Pse only)."""
    base = load_config(path, overrides)
    factors = setting_factors(setting)
    shift = [f"synthetic.shift.{k}={v}" for k, v in factors.items()]
    if setting in CONTROLS:
        key, value = CONTROLS[setting]
        shift.append(f"{key}={value}")
    own = factors != base.synthetic.shift.model_dump() or setting in CONTROLS
    root = f"{base.data.root}-shift-{setting}" if own else base.data.root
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
GAP = "domain gap"
GAINS = (  # (label, A, B, block of the results table)
    ("1-Pse − 1-Pred, adaptation frames", "1-Pse", "1-Pred", PSEUDO_LABELS),
    ("1-Pse − 1-Pred, test frames", "1-Pse", "1-Pred", ADAPTATION),
    ("2-Pred − 1-Pred, test frames", "2-Pred", "1-Pred", ADAPTATION),
    ("2-Pred − 2-FT, generalization", "2-Pred", "2-FT", GENERALIZATION),
)
DIAGNOSTICS = ("corrected", "broken", "majority_share", "multi_view_share", "mapped_share")


def scene_values(raw: pd.DataFrame, source: str) -> pd.DataFrame:
    """One row per scene: the domain gap and each gain in points, a scene's seeds averaged
    first (only seeds where both sides of a gain were measured)."""
    gains = {GAP: domain_gap(check_metrics(raw, source))}
    values = build_table(raw, (ADAPTATION, GENERALIZATION, PSEUDO_LABELS), source=source).values
    for label, a, b, block in GAINS:
        pairs = scene_pairs(values, a, b, block, "accuracy")
        gains[label] = pd.Series((pairs["a"] - pairs["b"]).to_numpy(float),
                                 index=pairs["row"].astype(str), dtype=float)
    return pd.DataFrame(gains)


def _mean_ci(d: pd.Series, label: str) -> dict:
    d = d.dropna()
    lo, hi = t_interval(d.to_numpy(float))
    return {label: d.mean() if len(d) else np.nan, f"{label} CI low": lo,
            f"{label} CI high": hi, f"{label} n": len(d)}


def _setting_columns(setting: str) -> dict:
    if setting in CONTROLS:
        key, value = CONTROLS[setting]
        return {"setting": setting, "group": f"control: {key.rpartition('.')[2]}",
                "level": value}
    group, level = SETTINGS.get(setting, (None, np.nan))
    return {"setting": setting, "group": group or "all", "level": level}  # the default: all


def summarise(metrics: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """One row per setting: its group and level, the seeds, the pre-trained network's test
    accuracy and domain gap, its map's diagnostics (1-Pse) and the gains, with their 95% CIs
    over scenes."""
    rows = []
    for setting, raw in metrics.items():
        source = f"{setting}/metrics.csv"
        df = check_metrics(raw, source)
        row = _setting_columns(setting) | {"seeds": df["seed"].nunique()}
        pse = df[(df["method"] == "1-Pse") & (df["stream"] == "adapt")]
        test_pse = df[(df["method"] == "1-Pse") & (df["stream"] == "test")]
        for k in DIAGNOSTICS:
            src = test_pse if k == "mapped_share" else pse
            if k in src:
                row[k] = 100.0 * pd.to_numeric(src[k], errors="coerce").mean()
        pred = df[(df["method"] == "1-Pred") & (df["stream"] == "test")]
        row["1-Pred test"] = 100.0 * pred["accuracy"].mean()
        scenes = scene_values(raw, source)
        for label in scenes:
            row |= _mean_ci(scenes[label], label)
        rows.append(row)
    return pd.DataFrame(rows)


def differences(metrics: dict[str, pd.DataFrame]) -> pd.DataFrame:
    """Per other setting and gain, the gain's difference to the default's, paired by scene (the
    settings share rooms and seeds): mean, 95% CI, exact sign-flip p and Holm's correction over
    all rows."""
    if DEFAULT not in metrics:
        return pd.DataFrame()
    default = scene_values(metrics[DEFAULT], f"{DEFAULT}/metrics.csv")
    rows = []
    for setting, raw in metrics.items():
        if setting == DEFAULT:
            continue
        scenes = scene_values(raw, f"{setting}/metrics.csv")
        for label, *_ in GAINS:
            both = pd.concat([scenes[label], default[label]], axis=1, keys=["s", "d"]).dropna()
            d = both["s"] - both["d"]
            rows.append(_setting_columns(setting) | {"gain": label}
                        | _mean_ci(d, "difference") | {"p": sign_flip_p(d.to_numpy(float))})
    out = pd.DataFrame(rows)
    return out.assign(p_holm=holm(out["p"])) if len(out) else out


def _counts_text(ns) -> str:
    ns = sorted({int(n) for n in ns if n})
    return "/".join(map(str, ns)) or "0"


def _unit_text(summary: pd.DataFrame) -> str:
    n = _counts_text(summary[[f"{c} n" for c in (GAP, *(g[0] for g in GAINS))]].to_numpy().ravel())
    seeds = _counts_text(summary["seeds"])
    return (f"unit: scene, n = {n} scenes (seeds averaged within a scene), {seeds} "
            f"seed{'' if seeds == '1' else 's'} per scene; 95% CI: paired t-interval over scenes")


def _pairing_text() -> str:
    by_pairing: dict[str, list[str]] = {}
    for group in GROUPS:
        by_pairing.setdefault(pairing(group), []).append(group)
    by_pairing.setdefault("scene by scene", []).extend(CONTROLS)
    return "; ".join(f"paired with the default {p}: {', '.join(gs)}"
                     for p, gs in by_pairing.items())


def _interval(r, label: str, digits: int = 2) -> str:
    if pd.isna(r[label]):
        return "—"
    lo, hi = r[f"{label} CI low"], r[f"{label} CI high"]
    ci = "" if pd.isna(lo) else f" [{lo:+.{digits}f}, {hi:+.{digits}f}]"
    return f"{r[label]:+.{digits}f}{ci}"


def to_markdown(summary: pd.DataFrame, diffs: pd.DataFrame) -> str:

    def pct(v):
        return "—" if pd.isna(v) else f"{v:.1f}"

    def level(r):
        return "" if pd.isna(r["level"]) else str(r["level"])

    unit = _unit_text(summary)
    factors = "; ".join(f"{g}: {', '.join(fs)} (paired {pairing(g)})"
                        for g, fs in GROUPS.items())
    design = (
        "One group of shift factors at a time is set to a share (*level*) of its full strength "
        f"({', '.join(map(str, LEVELS))}; a factor's value = level × its full "
        "strength, materials 0.3, the others 1), the other groups held at the frozen default's "
        f"{DEFAULT_LEVEL:g}; level {DEFAULT_LEVEL:g} of every group is the `default` run. Groups: "
        f"{factors}. The settings share the rooms (but for their clutter), the seeds and the "
        "pre-trained networks; they share the camera paths unless they change viewpoint or "
        "clutter. Controls: the default's shift with a realism factor of the data changed ("
        + ", ".join(f"`{c}`: {k} = {v:g}" for c, (k, v) in CONTROLS.items())
        + "; with no revisit the test frames look at views the map has not seen as often).\n\n")
    diag_header = ["Setting", "Group", "Level", "1-Pred test acc.", "Domain gap [95% CI]",
                   "corrected", "broken", "majority share", "≥3-frame voxels",
                   "mapped test pixels"]
    diag = [[r["setting"], r["group"], level(r), pct(r["1-Pred test"]),
             _interval(r, GAP, 1), *(pct(r.get(k)) for k in DIAGNOSTICS)]
            for _, r in summary.iterrows()]
    gain_header = ["Setting", "Group", "Level", *(g[0] for g in GAINS)]
    gains = [[r["setting"], r["group"], level(r), *(_interval(r, g[0]) for g in GAINS)]
             for _, r in summary.iterrows()]
    md = (
        "# Shift sweep: when does 3D fusion help?\n\n" + design
        + f"**Settings**; {unit}. Domain gap = the pre-trained network's source accuracy − its "
        "accuracy on the adaptation scenes' test frames (points). Map diagnostics of the "
        "pre-trained network's map (1-Pse), means in %: *corrected* = share of the network's "
        "wrong pixels on the adaptation frames that the pseudo-labels get right, *broken* = "
        "share of its right pixels they get wrong, *majority share* = mean share of a voxel's "
        "votes for its winning class, *≥3-frame voxels* = share of labelled voxels seen from at "
        "least 3 frames, *mapped test pixels* = share of test-frame pixels that hit a labelled "
        "surface of the map.\n\n"
        + markdown_table(diag_header, diag, "lllrrrrrrr")
        + f"\n**Gains** in accuracy points, mean [95% CI]; {unit}.\n\n"
        + markdown_table(gain_header, gains, "lll" + "r" * len(GAINS))
    )
    figures = (f"\nFigures: `sweep_gains.png` (the gains) and `sweep_gap.png` (the domain gap) "
               "against the level, one line per group, the controls beside the default's "
               f"point; {unit}.\n")
    if diffs.empty:
        return md + "\nNo difference to the default: the `default` setting was not run.\n" + figures
    n = _counts_text(diffs["difference n"])
    smallest = 2.0 ** (1 - int(diffs["difference n"].max()))
    rows = [[r["setting"], r["gain"], _interval(r, "difference"), f"{r['p']:.3g}",
             f"{r['p_holm']:.3g}"] for _, r in diffs.iterrows()]
    return md + (
        f"\n**Difference to the default** of each gain, setting − default, paired by scene; "
        f"unit: scene, n = {n} scenes (seeds averaged within a scene); {_pairing_text()}. "
        "Mean [95% paired t-interval] in points; p: exact two-sided sign-flip test over scenes; "
        f"p (Holm): Holm's correction over the {len(rows)} comparisons of this table; with n "
        f"scenes the smallest attainable p is 2/2^n ({smallest:.3g} here).\n\n"
        + markdown_table(["Setting", "Gain", "Δ [95% CI]", "p", "p (Holm)"], rows, "llrrr")
        + figures
    )


def _point(by_setting: pd.DataFrame, setting: str, label: str):
    """(mean, distance down to the CI's low end, up to its high end), or None if not run."""
    if setting not in by_setting.index:
        return None
    r = by_setting.loc[setting]
    return r[label], abs(r[label] - r[f"{label} CI low"]), abs(r[f"{label} CI high"] - r[label])


def _strength_panel(ax, by_setting: pd.DataFrame, label: str) -> None:
    """One line per group through the shared default point, groups offset a little along x."""
    for i, group in enumerate(GROUPS):
        offset = 0.015 * (i - (len(GROUPS) - 1) / 2)
        pts = [(lv if lv == DEFAULT_LEVEL else lv + offset,
                _point(by_setting, DEFAULT if lv == DEFAULT_LEVEL else f"{group}-{lv}", label))
               for lv in LEVELS]
        pts = [(x, p) for x, p in pts if p is not None]
        own = [(x, p) for x, p in pts if x != DEFAULT_LEVEL]
        if not own:
            continue
        ax.plot([x for x, _ in pts], [p[0] for _, p in pts], "-", lw=1.2, color=f"C{i}",
                label=f"{group} (paired {pairing(group)})")
        ax.errorbar([x for x, _ in own], [p[0] for _, p in own],
                    yerr=[[p[1] for _, p in own], [p[2] for _, p in own]], fmt="o",
                    color=f"C{i}", capsize=3)
    if (d := _point(by_setting, DEFAULT, label)) is not None:
        ax.errorbar([DEFAULT_LEVEL], [d[0]], yerr=[[d[1]], [d[2]]], fmt="s", color="black",
                    capsize=3, label=f"default (every group at {DEFAULT_LEVEL:g})")
    for k, control in enumerate(CONTROLS):  # the default's shift: beside the default's point
        if (c := _point(by_setting, control, label)) is not None:
            ax.errorbar([DEFAULT_LEVEL + 0.04 * (k + 1)], [c[0]], yerr=[[c[1]], [c[2]]],
                        fmt="D", mfc="white", color="dimgrey", capsize=3,
                        label=f"{control} (control at the default's shift)")
    ax.axhline(0, color="grey", lw=0.8)
    ax.set_title(label, fontsize=10)
    ax.set_xticks(LEVELS)
    ax.set_xlim(LEVELS[0] - 0.08, LEVELS[-1] + 0.08)
    ax.set_xlabel("the group's strength (share of full)")


def strength_figure(summary: pd.DataFrame, labels: list[str], path: Path,
                    ylabel: str) -> Path:
    """One panel per label: its mean against the group's level, with 95% CI error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_setting = summary.set_index("setting")
    cols = min(len(labels), 2)
    rows = -(-len(labels) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(max(5.2 * cols, 6.4), 3.4 * rows + 1.1),
                             squeeze=False)
    for ax, label in zip(axes.flat, labels, strict=False):
        _strength_panel(ax, by_setting, label)
        ax.set_ylabel(ylabel)
    for ax in axes.flat[len(labels):]:
        ax.set_visible(False)
    handles, names = axes.flat[0].get_legend_handles_labels()
    fig.legend(handles, names, loc="lower center", ncol=2, fontsize=8, frameon=False)
    n = _counts_text(summary[[f"{c} n" for c in labels]].to_numpy().ravel())
    fig.suptitle(f"mean over scenes, error bars: 95% CI\n(unit: scene, n = {n} scenes, seeds "
                 "averaged within a scene)", fontsize=9)
    fig.tight_layout(rect=(0, 0.07 if rows > 1 else 0.14, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write_sweep_report(results: Path, runs: dict[str, Path]) -> list[Path]:

    metrics = {s: read_csv(folder / "metrics.csv", f"{folder}/metrics.csv")
               for s, folder in runs.items()}
    summary, diffs = summarise(metrics), differences(metrics)
    results.mkdir(parents=True, exist_ok=True)
    out = [results / "sweep.csv", results / "sweep_differences.csv", results / "sweep.md",
           results / "sweep_gains.png", results / "sweep_gap.png"]
    summary.to_csv(out[0], index=False, float_format="%.4f")
    diffs.to_csv(out[1], index=False, float_format="%.4f")
    out[2].write_text(to_markdown(summary, diffs))
    strength_figure(summary, [g[0] for g in GAINS], out[3], "accuracy gain (points)")
    strength_figure(summary, [GAP], out[4], "domain gap (points)")
    return out
