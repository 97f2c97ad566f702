"""Why pseudo-labels score as they do: per scene and label source (1-Pse from the pre-trained
network, k-Pse from a strategy's round k−1 network, GT-Pse from ground truth), the labelling
network next to its pseudo-labels, the pixels the map corrected or broke, and how consistent
and complete the map is (``diagnostics.md`` / ``diagnostics.csv``).

Read from the ``pse`` rows of metrics.csv (with their diagnostic columns,
:data:`scenecl.benchmark.pipeline.measurement.DIAGNOSTICS`), the labelling network's ``pred``
row on the adaptation frames, and its ``pred`` row on the test frames. A metrics.csv written
before the diagnostic columns existed has no such table; one written before
:data:`LATER_DIAGNOSTICS` has those columns empty.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from scenecl.benchmark.pipeline.measurement import (
    DIAGNOSTICS,
    GROUND_TRUTH,
    LABELLED,
    PRED,
    PRETRAINED,
    PSE,
)
from scenecl.benchmark.report.names import primary_selection
from scenecl.benchmark.report.tables import markdown_table, method_meta, method_order

KEYS = ["scene", "strategy", "round", "seed"]  # one labelling
LATER_DIAGNOSTICS = ("mapped_accuracy",)  # added to metrics.csv after the others
MEAN = "mean"
# column → (Markdown header, explanation); values are percentages
COLUMNS = {
    "net_adapt": ("Net adapt", "accuracy of the labelling network's own predictions on the "
                  "adaptation frames (the frames it labels and is then trained on)."),
    "pse_adapt": ("Pse adapt", "accuracy of the pseudo-labels rendered from the map on those "
                  "frames: the training targets."),
    "gain_adapt": ("Gain adapt", "Pse adapt − Net adapt, in points: what mapping adds on the "
                   "training frames, the room adaptation has to improve the network."),
    "net_test": ("Net test", "accuracy of the labelling network on the scene's test frames."),
    "pse_test": ("Pse test", "accuracy of the map rendered at the test poses (the test frames "
                 "never entered the map)."),
    "gain_test": ("Gain test", "Pse test − Net test, in points."),
    "corrected_adapt": ("Corrected", "of the labelled adaptation pixels the network gets "
                        "wrong, the share whose pseudo-label is right."),
    "broken_adapt": ("Broken", "of the labelled adaptation pixels the network gets right, the "
                     "share whose pseudo-label is another class (an undefined one breaks "
                     "nothing)."),
    "majority_share": ("Majority", "mean over the map's labelled voxels of the share of their "
                       "votes that went to the winning class: 100 = all views agreed."),
    "multi_view_share": ("≥3 views", "share of the labelled voxels that at least 3 frames "
                         "voted in: how much of the map multi-view fusion could correct."),
    "mapped_test": ("Mapped test", "share of the labelled test pixels that hit a labelled "
                    "surface of the map (the rest is filled with the network's prediction)."),
    "mapped_accuracy_test": ("Pse test mapped", "accuracy of the map on those pixels alone: "
                             "Pse test without what the unmapped pixels add or cost."),
}
# the same for the other split
CSV_ONLY = ("corrected_test", "broken_test", "mapped_adapt", "mapped_accuracy_adapt")


def _per_labelling(rows: pd.DataFrame, columns: dict[str, str]) -> pd.DataFrame:
    """``columns`` of ``rows`` (metrics.csv name → table name), one line per labelling."""
    return rows.groupby(KEYS)[list(columns)].mean().rename(columns=columns)


def _labelling_net(strategy: str) -> str:
    """Checkpoint selection of the network a strategy labels with (the one it saves)."""
    return "last" if strategy in (PRETRAINED, GROUND_TRUTH) else primary_selection(strategy)


def diagnostics_table(df: pd.DataFrame, scenes: list[str] | None = None) -> pd.DataFrame | None:
    """One row per scene and label source (mean over seeds) and a ``mean`` row per label
    source (over scenes), in percent; None without diagnostic columns or pseudo-labels.
    ``df``: checked metrics (:func:`scenecl.benchmark.report.tables.check_metrics`)."""
    if not set(DIAGNOSTICS) - set(LATER_DIAGNOSTICS) <= set(df.columns) \
            or not (df["kind"] == PSE).any():
        return None
    d = df.copy()
    for c in set(LATER_DIAGNOSTICS) - set(d.columns):
        d[c] = np.nan
    for c in ("accuracy", *DIAGNOSTICS):
        d[c] = pd.to_numeric(d[c], errors="coerce")
    pse, pred = d[d["kind"] == PSE], d[d["kind"] == PRED]
    net_test = pred[(pred["stream"] == "test") & (pred["eval_scene"].isna()
                                                 | (pred["eval_scene"] == pred["scene"]))]
    net_test = net_test[net_test["selection"] == net_test["strategy"].map(_labelling_net)]
    t = pd.concat([
        pse.groupby(KEYS)["method"].first(),
        _per_labelling(pse[pse["stream"] == LABELLED], {
            "accuracy": "pse_adapt", "corrected": "corrected_adapt", "broken": "broken_adapt",
            "majority_share": "majority_share", "multi_view_share": "multi_view_share",
            "mapped_share": "mapped_adapt", "mapped_accuracy": "mapped_accuracy_adapt"}),
        _per_labelling(pse[pse["stream"] == "test"], {
            "accuracy": "pse_test", "corrected": "corrected_test", "broken": "broken_test",
            "mapped_share": "mapped_test", "mapped_accuracy": "mapped_accuracy_test"}),
        _per_labelling(pred[pred["stream"] == LABELLED], {"accuracy": "net_adapt"}),
        _per_labelling(net_test, {"accuracy": "net_test"}),
    ], axis=1).reset_index()  # fmt: skip
    t = t.dropna(subset=["method"])  # a network without pseudo-labels of its own
    g = t.groupby(["scene", "method"], sort=False)
    numbers = [c for c in t.columns if c not in (*KEYS, "method")]
    t = g[numbers].mean().mul(100.0).assign(seeds=g["seed"].nunique()).reset_index()
    t["gain_adapt"] = t["pse_adapt"] - t["net_adapt"]
    t["gain_test"] = t["pse_test"] - t["net_test"]
    order = method_order(t["method"], method_meta(df))
    present = list(dict.fromkeys(t["scene"]))
    rows = [s for s in scenes or [] if s in present]
    rows += [s for s in present if s not in rows]
    t["scene"] = pd.Categorical(t["scene"], rows, ordered=True)
    t["method"] = pd.Categorical(t["method"], order, ordered=True)
    t = t.sort_values(["scene", "method"]).astype({"scene": str, "method": str})
    mean = t.groupby("method", sort=False).mean(numeric_only=True).reset_index()
    mean = mean.assign(scene=MEAN, seeds=t.groupby("method", sort=False)["seeds"].max().values)
    out = pd.concat([t, mean], ignore_index=True)
    return out.rename(columns={"method": "labels"})[
        ["scene", "labels", "seeds", *COLUMNS, *CSV_ONLY]]


def _cell(v: float, signed: bool = False) -> str:
    if v is None or not np.isfinite(v):
        return "–"
    return f"{v:+.1f}" if signed else f"{v:.1f}"


def to_markdown(table: pd.DataFrame) -> str:
    seeds = int(table["seeds"].max())
    intro = (f"Percent; {'mean over ' + str(seeds) + ' seeds' if seeds > 1 else 'one seed'}; "
             f"**{MEAN}**: the mean over scenes. Labels: where the fused labels came from "
             "(1-Pse: the pre-trained network, k-Pse: a strategy's network after k−1 rounds, "
             "GT-Pse: ground truth; – where a column does not apply).\n\n")
    intro += "".join(f"- **{h}**: {text}\n" for h, text in COLUMNS.values()) + "\n"
    header = ["Scene", "Labels", *(h for h, _ in COLUMNS.values())]
    rows = [[f"**{r['scene']}**" if r["scene"] == MEAN else r["scene"], r["labels"],
             *(_cell(r[c], c.startswith("gain")) for c in COLUMNS)]
            for _, r in table.iterrows()]  # fmt: skip
    return intro + markdown_table(header, rows, "ll" + "r" * len(COLUMNS))
