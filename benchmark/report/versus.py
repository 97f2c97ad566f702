"""A run against a baseline run of the same scenes: did one changed factor move the paper's
findings? (``scenecl report --run VARIANT --versus BASE``.)

For each finding of :data:`.findings.CLAIMS` (A − B, or a level), per scene: its value in the
variant minus its value in the baseline, each the mean over the seeds that both runs measured
(a scene's seeds are not replicates). The scene is the unit: mean, paired 95% t-interval, exact
sign-flip p over scenes, Holm's correction over the table's rows. A one-factor experiment (say,
``adapt.epochs=24`` with the baseline's data, seeds and networks) is then paired scene by scene
with the run it varies.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from scenecl.benchmark.report import stats
from scenecl.benchmark.report.findings import CLAIMS, Claim
from scenecl.benchmark.report.tables import AVG, ResultTable, markdown_table

COLUMNS = ("finding", "unit", "variant", "baseline", "delta", "lo", "hi", "n", "seeds", "p",
           "p_holm")


@dataclass
class Delta:
    finding: str
    unit: str  # of the values: "pp" (A − B) or "%" (a level)
    variant: float  # the finding's value, mean over the common scenes
    baseline: float
    delta: float  # variant − baseline, mean over scenes (points)
    lo: float
    hi: float
    n: int  # scenes both runs measured
    seeds: int  # the most seeds of a scene that both runs measured
    p: float
    p_holm: float = np.nan


def _per_scene_seed(table: ResultTable, claim: Claim) -> pd.Series:
    """The claim's value (A − B, or A) per (scene, seed), in points."""
    v = table.values
    v = v[(v["block"] == claim.block.name) & (v["metric"] == claim.metric) & (v["row"] != AVG)]
    wide = v.pivot_table(index=["row", "seed"], columns="method", values="value",
                         aggfunc="mean")
    if claim.a not in wide.columns or (claim.b is not None and claim.b not in wide.columns):
        return pd.Series(dtype=float, index=pd.MultiIndex.from_arrays([[], []],
                                                                      names=["row", "seed"]))
    value = wide[claim.a] - wide[claim.b] if claim.b is not None else wide[claim.a]
    return value.dropna()


def delta(variant: ResultTable, baseline: ResultTable, claim: Claim) -> Delta:
    unit = "pp" if claim.b is not None else "%"
    both = pd.concat([_per_scene_seed(variant, claim), _per_scene_seed(baseline, claim)],
                     axis=1, keys=["variant", "baseline"]).dropna()
    if both.empty:  # not measured by both runs on a common scene and seed
        return Delta(claim.finding, unit, np.nan, np.nan, np.nan, np.nan, np.nan, 0, 0, np.nan)
    per_scene = both.groupby(level="row", sort=False)
    means = per_scene.mean()
    d = (means["variant"] - means["baseline"]).to_numpy(float)
    lo, hi = stats.t_interval(d)
    return Delta(claim.finding, unit, float(means["variant"].mean()),
                 float(means["baseline"].mean()), float(d.mean()), lo, hi, len(d),
                 int(per_scene.size().max()), stats.sign_flip_p(d))


def versus(variant: ResultTable, baseline: ResultTable) -> list[Delta]:
    """Every finding that both runs measured, with Holm's correction over them."""
    rows = [r for r in (delta(variant, baseline, c) for c in CLAIMS) if r.n]
    for r, adjusted in zip(rows, stats.holm([r.p for r in rows]), strict=True):
        r.p_holm = float(adjusted)
    return rows


def to_frame(rows: list[Delta]) -> pd.DataFrame:
    frame = pd.DataFrame([asdict(r) for r in rows], columns=list(COLUMNS))
    return frame.round({"variant": 2, "baseline": 2, "delta": 2, "lo": 2, "hi": 2, "p": 4,
                        "p_holm": 4})


def to_markdown(rows: list[Delta], variant: str, baseline: str) -> str:
    if not rows:
        return (f"Runs {variant} and {baseline} share no scene and seed on which both measured "
                "a finding: nothing to compare.\n")
    ns = sorted({r.n for r in rows})
    seeds = sorted({r.seeds for r in rows})
    body = [[r.finding, *(f"{v:+.1f}" if r.unit == "pp" else f"{v:.1f}"
                          for v in (r.variant, r.baseline)),
             f"{r.delta:+.2f}", "–" if not np.isfinite(r.lo) else f"[{r.lo:+.2f}, {r.hi:+.2f}]",
             str(r.n), f"{r.p:.3g}", f"{r.p_holm:.3g}"] for r in rows]
    smallest = 2.0 ** (1 - max(ns))
    return (
        f"Each finding of the paper's Table I in run {variant} against run {baseline}. Unit: "
        f"the scene (n = {'/'.join(map(str, ns))} scenes that both runs measured; "
        f"{'/'.join(map(str, seeds))} seed(s) per scene, those both runs measured, averaged "
        "within the scene first). Values: A − B in points, or the level in % (the mean over "
        f"the scenes); Δ = {variant} − {baseline}, mean over scenes with its paired 95% "
        "t-interval; p: exact two-sided sign-flip test over scenes; p (Holm): Holm's correction "
        f"over the {len(rows)} rows (the smallest attainable p is {smallest:.3g}).\n\n"
        + markdown_table(["Finding", variant, baseline, "Δ", "95% CI", "n", "p", "p (Holm)"],
                         body, "lrrrrrrr")
    )


__all__ = ["Delta", "delta", "to_frame", "to_markdown", "versus"]
