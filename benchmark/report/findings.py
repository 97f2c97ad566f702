"""The paper's qualitative findings (Table tab:verify), each tested on a run, with a verdict.

One row per finding: the paper's value (from its published AVG row, :mod:`.paper`), ours with its
95% interval over scenes (the unit; a scene's seeds are averaged first, :mod:`.stats`), n, and a
verdict by a rule fixed here, before any result is seen:

- ``A > B``: *reproduced* when the whole interval of A − B lies above 0, *not reproduced* when it
  lies at or below 0 (the opposite sign or none), *inconclusive* when it contains 0 from below;
- ``A ≈ B`` (the paper's "not significant"): *reproduced* when the interval lies within
  ±:data:`EQUIVALENCE` points, *not reproduced* when it lies wholly outside, else inconclusive;
- ``A − B > bound``: as ``A > B`` with the bound in place of 0;
- a level (GT-Pse): *reproduced* when the interval lies within ±:data:`LEVEL_TOLERANCE` of the
  paper's value, *not reproduced* when wholly outside, else inconclusive.

A finding whose methods the run did not measure is *inconclusive* with n = 0.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from scenecl.benchmark.report import paper, stats
from scenecl.benchmark.report.tables import (
    ADAPTATION,
    AVG,
    GENERALIZATION,
    Block,
    ResultTable,
    markdown_table,
)

EQUIVALENCE = 2.0  # points: "≈" holds when the 95% interval of A − B lies within ±2
LEVEL_TOLERANCE = 5.0  # points around the paper's level
FORGETTING_BOUND = -5.0  # "little forgetting": Gen 2-Pred − 1-Pred above −5 (twice the paper's)
REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE = "reproduced", "not reproduced", "inconclusive"
COLUMNS = ("finding", "paper", "measured", "lo", "hi", "unit", "n", "verdict")


@dataclass(frozen=True)
class Claim:
    finding: str
    kind: str  # "greater", "equivalent", "above" (A − B > bound), "level"
    a: str
    b: str | None
    block: Block
    metric: str
    bound: float = 0.0


# The qualitative statements of the paper's Table tab:verify and their text (Sec. V)
CLAIMS = (
    Claim("1-Pse > 1-Pred (Adaptation, accuracy)", "greater", "1-Pse", "1-Pred", ADAPTATION,
          "accuracy"),
    Claim("1-Pse > 1-Pred (Adaptation, mIoU)", "greater", "1-Pse", "1-Pred", ADAPTATION, "miou"),
    Claim("2-Pred > 1-Pred (Adaptation, accuracy)", "greater", "2-Pred", "1-Pred", ADAPTATION,
          "accuracy"),
    Claim("2-Pred > 1-Pred (Adaptation, mIoU)", "greater", "2-Pred", "1-Pred", ADAPTATION,
          "miou"),
    Claim(f"2-Pred ≈ 2-FT (Adaptation, accuracy; within ±{EQUIVALENCE:g})", "equivalent",
          "2-Pred", "2-FT", ADAPTATION, "accuracy"),
    Claim("replay > fine-tuning on generalization: 2-Pred > 2-FT (Gen., accuracy)", "greater",
          "2-Pred", "2-FT", GENERALIZATION, "accuracy"),
    Claim(f"little forgetting under replay: Gen. 2-Pred − 1-Pred > {FORGETTING_BOUND:g} "
          "(accuracy)", "above", "2-Pred", "1-Pred", GENERALIZATION, "accuracy",
          FORGETTING_BOUND),
    Claim("a third round does not help: 2-Pred > 3-Pred (Adaptation, accuracy)", "greater",
          "2-Pred", "3-Pred", ADAPTATION, "accuracy"),
    Claim("2-Pred > URMA (Adaptation, accuracy)", "greater", "2-Pred", "URMA", ADAPTATION,
          "accuracy"),
    Claim("2-Pred > URMA (Gen., accuracy)", "greater", "2-Pred", "URMA", GENERALIZATION,
          "accuracy"),
    Claim("2-Pred > 1-Pse (Adaptation, accuracy)", "greater", "2-Pred", "1-Pse", ADAPTATION,
          "accuracy"),
    Claim("2-Pred > 1-Pse (Adaptation, mIoU)", "greater", "2-Pred", "1-Pse", ADAPTATION, "miou"),
    Claim(f"GT-Pse level (Adaptation, accuracy; within ±{LEVEL_TOLERANCE:g} of the paper)",
          "level", "GT-Pse", None, ADAPTATION, "accuracy"),
)


@dataclass
class Finding:
    finding: str
    paper: float
    measured: float
    lo: float
    hi: float
    unit: str
    n: int
    verdict: str


def _paper_value(table: ResultTable, claim: Claim) -> float:
    a = table.cell(claim.metric, claim.block, claim.a, AVG)
    if claim.b is None:
        return a[0]
    return a[0] - table.cell(claim.metric, claim.block, claim.b, AVG)[0]


def verdict(claim: Claim, paper_value: float, lo: float, hi: float) -> str:
    """The verdict of one claim from the 95% interval [lo, hi] (NaN: inconclusive)."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        return INCONCLUSIVE
    if claim.kind in ("greater", "above"):
        if lo > claim.bound:
            return REPRODUCED
        return NOT_REPRODUCED if hi <= claim.bound else INCONCLUSIVE
    centre, margin = ((0.0, EQUIVALENCE) if claim.kind == "equivalent"
                      else (paper_value, LEVEL_TOLERANCE))
    if centre - margin <= lo and hi <= centre + margin:
        return REPRODUCED
    if hi < centre - margin or lo > centre + margin:
        return NOT_REPRODUCED
    return INCONCLUSIVE


def _measure(table: ResultTable, claim: Claim) -> tuple[float, float, float, int]:
    """Ours: the mean over scenes, its 95% t-interval and n (scenes)."""
    if claim.b is None:
        per_scene = stats.scene_means(table.values, claim.a, claim.block,
                                      claim.metric).to_numpy(float)
        if per_scene.size == 0:
            return np.nan, np.nan, np.nan, 0
        lo, hi = stats.t_interval(per_scene)
        return float(per_scene.mean()), lo, hi, int(per_scene.size)
    c = stats.compare(table, claim.a, claim.b, claim.block, claim.metric)
    if c is None:
        return np.nan, np.nan, np.nan, 0
    return c.diff, c.ci_low, c.ci_high, c.n


def findings(table: ResultTable) -> list[Finding]:
    published = paper.paper_table()
    return [tested(table, claim, _paper_value(published, claim)) for claim in CLAIMS]


def tested(table: ResultTable, claim: Claim, paper_value: float = np.nan) -> Finding:
    """``claim`` tested on ``table``; ``paper_value``: the paper's (NaN for a claim it did not
    test, such as the online protocol's)."""
    measured, lo, hi, n = _measure(table, claim)
    unit = "% (mean over scenes)" if claim.b is None else "pp (A − B, mean over scenes)"
    return Finding(claim.finding, round(paper_value, 2), measured, lo, hi, unit, n,
                   verdict(claim, paper_value, lo, hi))


def to_frame(rows: list[Finding]) -> pd.DataFrame:
    frame = pd.DataFrame([asdict(r) for r in rows], columns=list(COLUMNS))
    return frame.round({"measured": 2, "lo": 2, "hi": 2})


def rows_markdown(rows: list[Finding], with_paper: bool = True) -> str:
    """The findings as a Markdown table (``with_paper``: with the paper's values)."""

    def num(v: float, sign: bool) -> str:
        return "–" if not np.isfinite(v) else (f"{v:+.1f}" if sign else f"{v:.1f}")

    body = []
    for r in rows:
        sign = r.unit.startswith("pp")
        interval = "–" if not np.isfinite(r.lo) else f"[{num(r.lo, sign)}, {num(r.hi, sign)}]"
        body.append([r.finding, *([num(r.paper, sign)] if with_paper else []),
                     num(r.measured, sign), interval, r.unit, str(r.n),
                     f"**{r.verdict}**" if r.verdict != INCONCLUSIVE else r.verdict])
    header = ["Finding", *(["Paper"] if with_paper else []), "Measured", "95% CI", "Unit", "n",
              "Verdict"]
    return markdown_table(header, body, "l" + "r" * (len(header) - 4) + "lrl")


def to_markdown(rows: list[Finding], table: ResultTable) -> str:
    seeds = table.seeds
    intro = (
        f"The findings of the paper's Table I tested on this run. Unit: the scene (n scenes; "
        f"{len(seeds)} seed(s), averaged within each scene first, not counted as units). "
        "Paper: its published AVG row (5 ScanNet scenes). Measured: the mean over scenes with "
        "its paired 95% t-interval. Verdicts by fixed rules (scenecl.benchmark.report.findings):"
        " A > B is reproduced when the whole interval lies above 0 and not reproduced when it "
        f"lies at or below 0; A ≈ B is reproduced when it lies within ±{EQUIVALENCE:g} points; "
        f"the GT-Pse level when it lies within ±{LEVEL_TOLERANCE:g} points of the paper's; "
        "otherwise inconclusive. A finding whose methods this run did not measure has n = 0.\n\n"
    )
    return intro + rows_markdown(rows)


__all__ = ["CLAIMS", "Claim", "Finding", "findings", "rows_markdown", "tested", "to_frame",
           "to_markdown", "verdict"]
