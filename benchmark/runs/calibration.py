"""``scenecl calibrate``: choose the synthetic benchmark's shift strength from properties of the
data and of the pre-trained network only, on the development scenes.

The dev set is the preset's own scenes (``synthetic.seed: 0``); held-out benchmarks use a
generator seed that calibration never saw. Each candidate scales every shift factor by one
strength ``s`` (materials: ``s`` × 0.3, the others ``s``) and is an ordinary run of the base
config with no adaptation (``adapt.strategies=[]``: the pre-trained network, its map and the map
of the ground truth), so no method's outcome can enter the choice.

Measured per candidate, with ScanNet's values as published in the paper's Table I (Frey et al.,
RA-L 2022: 5 ScanNet scenes, Fast-SCNN pre-trained on ScanNet):

- source accuracy: the pre-trained network on the pre-training test split (ScanNet 60.7);
- domain gap: source accuracy − its accuracy on the adaptation scenes' test frames (60.7 − 51.5
  = 9.2 points);
- GT-Pse: the ground truth fused and rendered back, on all labelled test pixels (93.0), its
  coverage (share of labelled test pixels that hit a labelled surface) and its accuracy on those
  mapped pixels.

The rule, fixed before any candidate is run: the strength whose domain gap (mean over the dev
scenes) is nearest ScanNet's 9.2 points, among candidates whose source accuracy lies in
:data:`SOURCE_RANGE`; a tie goes to the weaker shift. GT-Pse is reported against ScanNet's, not
targeted: it follows from the realism factors (pose error, label-filt holes, revisits).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

from scenecl.benchmark.config import Config, load_config
from scenecl.benchmark.data.synthetic.shift import FACTORS, FULL
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.home import project_path
from scenecl.benchmark.report.sources import read_csv
from scenecl.benchmark.report.stats import t_interval
from scenecl.benchmark.report.tables import check_metrics, markdown_table

log = logging.getLogger(__name__)

STRENGTHS = (0.35, 0.5, 0.65, 0.8)
SCANNET = {"source accuracy": 60.7, "domain gap": 60.7 - 51.5, "GT-Pse": 93.0}
SOURCE_RANGE = (55.0, 70.0)
FOLDER = "calibration"


def candidate_name(strength: float) -> str:
    return f"shift-{strength:.2f}"


def candidate_config(path, overrides: list[str], strength: float) -> Config:
    """The base config with every factor at ``strength`` of its full strength, no adaptation,
    its own data root and run name, in ``results/calibration/``."""
    base = load_config(path, overrides)
    name = candidate_name(strength)
    shift = [f"synthetic.shift.{f}={round(strength * FULL[f], 6)}" for f in FACTORS]
    return load_config(path, [
        "adapt.strategies=[]", *overrides, *shift, f"name={name}",
        f"data.root={base.data.root}-calibration-{name}",
        f"results_dir={Path(base.results_dir) / FOLDER}",
    ])  # fmt: skip


def _scene_means(df: pd.DataFrame, method: str, stream: str, column: str) -> pd.Series:
    rows = df[(df["method"] == method) & (df["stream"] == stream)]
    if stream == "test" and "eval_scene" in rows:
        rows = rows[rows["eval_scene"].isna() | (rows["eval_scene"] == rows["scene"])]
    if column not in rows:
        return pd.Series(dtype=float)
    return 100.0 * pd.to_numeric(rows[column], errors="coerce").groupby(rows["scene"]).mean()


def domain_gap(df: pd.DataFrame) -> pd.Series:
    """Per scene, the domain gap in points: the pre-trained network's source accuracy (the
    pre-training test split) − its accuracy on the scene's test frames, each a mean over the
    scene's seeds."""
    source = _scene_means(df, "1-Pred", "pretrain_test", "accuracy")
    target = _scene_means(df, "1-Pred", "test", "accuracy")
    return (source - target).dropna()


def properties(df: pd.DataFrame) -> dict[str, float]:
    """The data's and the pre-trained network's properties from a run's checked metrics, as means
    over scenes (%): source accuracy, 1-Pred on the test frames, the gap, GT-Pse and its
    coverage and accuracy on mapped pixels. No method's outcome (not 1-Pse, not a gain) is
    among them, so none can steer the choice."""
    source = _scene_means(df, "1-Pred", "pretrain_test", "accuracy")
    target = _scene_means(df, "1-Pred", "test", "accuracy")
    gap = domain_gap(df)
    lo, hi = t_interval(gap.to_numpy())
    out = {
        "source accuracy": source.mean(), "1-Pred test": target.mean(),
        "domain gap": gap.mean(), "gap lo": lo, "gap hi": hi,
        "GT-Pse": _scene_means(df, "GT-Pse", "test", "accuracy").mean(),
        "GT-Pse coverage": _scene_means(df, "GT-Pse", "test", "mapped_share").mean(),
        "GT-Pse on mapped": _scene_means(df, "GT-Pse", "test", "mapped_accuracy").mean(),
        "scenes": float(len(gap)),
    }  # fmt: skip
    return {k: float(v) for k, v in out.items()}


def unlabelled_share(root: str | Path, scenes: list[str]) -> float:
    """Share (%) of the dev scenes' label pixels that are unlabelled (0), a mean over scenes of
    their sequences' label-filt images: the label holes the realism factor leaves."""
    from PIL import Image

    per_scene = []
    for scene in scenes:
        zero = total = 0
        for png in sorted(Path(root).glob(f"scans/{scene}_*/label-filt/*.png")):
            labels = np.asarray(Image.open(png))
            zero += int(np.count_nonzero(labels == 0))
            total += labels.size
        if total:
            per_scene.append(100.0 * zero / total)
    return float(np.mean(per_scene)) if per_scene else float("nan")


def choose(summary: pd.DataFrame) -> float:
    """The rule: the gap nearest ScanNet's among candidates with a plausible source accuracy;
    ties to the weaker shift."""
    lo, hi = SOURCE_RANGE
    ok = summary[summary["source accuracy"].between(lo, hi)]
    if ok.empty:
        raise UserError(f"calibration: no candidate has a source accuracy in [{lo:g}, {hi:g}]; "
                        "change the pre-training before calibrating the shift")
    distance = (ok["domain gap"] - SCANNET["domain gap"]).abs().round(6)
    best = ok.assign(distance=distance).sort_values(["distance", "strength"], kind="stable")
    return float(best["strength"].iloc[0])


def summarise(metrics: dict[float, pd.DataFrame],
              unlabelled: dict[float, float] | None = None) -> pd.DataFrame:

    unlabelled = unlabelled or {}
    rows = [{"strength": s, **properties(check_metrics(raw, candidate_name(s))),
             "unlabelled": unlabelled.get(s, np.nan)}
            for s, raw in sorted(metrics.items())]
    return pd.DataFrame(rows)


def to_markdown(summary: pd.DataFrame, chosen: float) -> str:

    cols = ["source accuracy", "1-Pred test", "domain gap", "GT-Pse", "GT-Pse coverage",
            "GT-Pse on mapped", "unlabelled"]

    def pct(v) -> str:
        return "–" if not np.isfinite(v) else f"{v:.1f}"

    def interval(r) -> str:
        return "–" if not np.isfinite(r["gap lo"]) else f"[{r['gap lo']:.1f}, {r['gap hi']:.1f}]"

    rows = [[f"**{r['strength']:.2f}**" if r["strength"] == chosen else f"{r['strength']:.2f}",
             *(pct(r[c]) for c in cols[:3]), interval(r), *(pct(r[c]) for c in cols[3:]),
             f"{int(r['scenes'])}"]
            for _, r in summary.iterrows()]
    scannet = ["ScanNet (paper)", pct(SCANNET["source accuracy"]), pct(51.5),
               pct(SCANNET["domain gap"]), "–", pct(SCANNET["GT-Pse"]), "–", "–", "–", "5"]
    header = ["Strength", *cols[:3], "gap 95% CI", *cols[3:], "n"]
    lo, hi = SOURCE_RANGE
    return (
        "# Calibration of the shift strength on the dev scenes\n\n"
        "Each candidate scales every shift factor by one strength (materials × 0.3). Properties "
        "of the data and of the pre-trained network only, in %, means over the dev scenes (n in "
        "the last column; unit: scene): no adaptation ran. Domain gap = source accuracy − "
        "1-Pred on the test frames, with its paired 95% t-interval over the dev scenes. "
        "GT-Pse: ground truth fused and rendered back, on all "
        "labelled test pixels; coverage: labelled test pixels that hit a labelled surface; on "
        "mapped: its accuracy there; unlabelled: label pixels left 0 (label-filt holes).\n\n"
        f"Rule (fixed before the runs): the domain gap nearest ScanNet's "
        f"{SCANNET['domain gap']:.1f} points among candidates with a source accuracy in "
        f"[{lo:g}, {hi:g}]; ties to the weaker shift. **Chosen: {chosen:.2f}.**\n\n"
        + markdown_table(header, [*rows, scannet], "l" + "r" * (len(header) - 1))
    )


def write_calibration(results: Path, runs: dict[float, Path],
                      cfgs: dict[float, Config] | None = None) -> list[Path]:

    metrics = {s: read_csv(folder / "metrics.csv", f"{folder}/metrics.csv")
               for s, folder in runs.items()}
    unlabelled = {s: unlabelled_share(project_path(c.data.root), c.data.scenes)
                  for s, c in (cfgs or {}).items()}
    summary = summarise(metrics, unlabelled)
    chosen = choose(summary)
    results.mkdir(parents=True, exist_ok=True)
    out = [results / "calibration.csv", results / "calibration.md"]
    summary.assign(chosen=summary["strength"] == chosen).to_csv(out[0], index=False,
                                                                float_format="%.4f")
    out[1].write_text(to_markdown(summary, chosen))
    return out


