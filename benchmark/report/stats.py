"""Paired comparisons of methods with the scene as the statistical unit.

Seeds are not replicates: two seeds of one scene share its rooms, trajectory and frames, and most
of the variance lies between scenes. Each scene therefore contributes one paired difference: the
mean over its seeds of A − B (only seeds where both were measured). Over the n scenes:

- Δ, the mean difference in percentage points, with a paired t-interval (95%);
- an exact two-sided sign-flip (permutation) p-value: under the null hypothesis that A and B are
  exchangeable within a scene, each scene's difference is as likely positive as negative, so p is
  the share of the 2^n sign patterns whose |sum| is at least the observed one. All patterns are
  counted (meet in the middle), so p is exact for any n; the smallest attainable p is
  2 / 2^n (0.0625 with 5 scenes): such rows say so;
- Holm's step-down correction over all comparisons of one table (one family);
- the wins, ties and losses of A over scenes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd
from scipy import stats as scipy_stats

from scenecl.benchmark.report.tables import (
    ADAPTATION,
    AVG,
    GENERALIZATION,
    METRICS,
    Block,
    ResultTable,
    markdown_table,
)

LEVEL = 0.95
UNIT = "scene"

# (A, B, block): the paper's claims, then the other rounds and URMA
COMPARISONS = (
    ("2-Pred", "1-Pred", ADAPTATION),
    ("2-Pred", "2-FT", ADAPTATION),
    ("2-Pred", "2-FT", GENERALIZATION),
    ("1-Pse", "1-Pred", ADAPTATION),
    ("2-Pred", "1-Pred", GENERALIZATION),
    ("2-Pred", "URMA", ADAPTATION),
    ("2-Pred", "URMA", GENERALIZATION),
    ("3-Pred", "2-Pred", ADAPTATION),
    ("2-Pred", "1-Pse", ADAPTATION),
)


@dataclass
class Comparison:
    a: str
    b: str
    block: str
    metric: str
    n: int  # scenes
    seeds: int  # most seeds averaged within a scene
    mean_a: float
    mean_b: float
    diff: float
    ci_low: float
    ci_high: float
    wins: int
    ties: int
    losses: int
    p: float  # exact sign-flip, two-sided
    p_holm: float = float("nan")
    note: str = ""

    @property
    def half_width(self) -> float:
        return (self.ci_high - self.ci_low) / 2


def t_interval(d, level: float = LEVEL) -> tuple[float, float]:
    """Paired t-interval of the mean of ``d``; NaN below two units."""
    d = np.asarray(d, float)
    if d.size < 2:
        return float("nan"), float("nan")
    half = scipy_stats.t.ppf((1 + level) / 2, d.size - 1) * d.std(ddof=1) / np.sqrt(d.size)
    return float(d.mean() - half), float(d.mean() + half)


def _signed_sums(x: np.ndarray) -> np.ndarray:
    """The sums of ±x over all 2^len(x) sign patterns."""
    sums = np.zeros(1)
    for v in x:
        sums = np.concatenate([sums + v, sums - v])
    return sums


def sign_flip_p(d) -> float:
    """Exact two-sided sign-flip p of the mean of paired differences ``d``: the share of the 2^n
    sign patterns with |Σ ±d| ≥ |Σ d|. The patterns are split in two halves whose sums are
    combined by sorting, so n = 40 costs two sets of 2^20 sums."""
    d = np.asarray(d, float)
    if d.size == 0:
        return float("nan")
    observed = abs(d.sum()) * (1 - 1e-9)  # the observed pattern itself counts despite rounding
    if observed <= 0:
        return 1.0
    d = np.abs(d)
    left, right = _signed_sums(d[: d.size // 2]), np.sort(_signed_sums(d[d.size // 2:]))
    upper = right.size - np.searchsorted(right, observed - left, side="left")
    lower = np.searchsorted(right, -observed - left, side="right")
    return float((upper.sum() + lower.sum()) / (left.size * right.size))


def holm(p) -> np.ndarray:
    """Holm's step-down adjusted p-values (NaN stays NaN and is not counted)."""
    p = np.asarray(p, float)
    out = np.full(p.shape, np.nan)
    ok = np.flatnonzero(np.isfinite(p))
    order = ok[np.argsort(p[ok], kind="stable")]
    m, running = len(order), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (m - rank) * p[i]))
        out[i] = running
    return out


def scene_means(values: pd.DataFrame, method: str, block: Block | str,
                metric: str) -> pd.Series:
    """Per scene, the mean over its seeds of one method's value."""
    name = block.name if isinstance(block, Block) else block
    v = values[(values["block"] == name) & (values["metric"] == metric)
               & (values["method"] == method) & (values["row"] != AVG)]
    return v.groupby("row", sort=False)["value"].mean()


def scene_pairs(values: pd.DataFrame, a: str, b: str, block: Block | str,
                metric: str) -> pd.DataFrame:
    """Per scene, the means over its seeds of A and B (seeds where both exist) and their seed
    count: columns row, a, b, seeds."""
    name = block.name if isinstance(block, Block) else block
    v = values[(values["block"] == name) & (values["metric"] == metric) & (values["row"] != AVG)]
    wide = v[v["method"].isin([a, b])].pivot_table(
        index=["row", "seed"], columns="method", values="value", aggfunc="mean"
    )
    if a not in wide.columns or b not in wide.columns:
        return pd.DataFrame(columns=["row", "a", "b", "seeds"])
    both = wide[[a, b]].dropna().reset_index()
    g = both.groupby("row", sort=False)
    return pd.DataFrame({"a": g[a].mean(), "b": g[b].mean(), "seeds": g.size()}).reset_index()


def _note(d: np.ndarray) -> str:
    nonzero = int(np.count_nonzero(np.round(d, 9)))
    if nonzero == 0:
        return "all differences are zero"
    smallest = 2.0 ** (1 - nonzero)
    if smallest >= 0.05:
        return f"{nonzero} scene(s) with a difference: the smallest attainable p is {smallest:.3g}"
    return ""


def compare(table: ResultTable, a: str, b: str, block: Block, metric: str) -> Comparison | None:
    pairs = scene_pairs(table.values, a, b, block, metric)
    if pairs.empty:
        return None
    d = (pairs["a"] - pairs["b"]).to_numpy(float)
    shown = np.round(d, 1)  # a tie is a difference that vanishes at the displayed precision
    lo, hi = t_interval(d)
    return Comparison(
        a=a, b=b, block=block.name, metric=metric, n=len(d), seeds=int(pairs["seeds"].max()),
        mean_a=float(pairs["a"].mean()), mean_b=float(pairs["b"].mean()), diff=float(d.mean()),
        ci_low=lo, ci_high=hi, wins=int((shown > 0).sum()), ties=int((shown == 0).sum()),
        losses=int((shown < 0).sum()), p=sign_flip_p(d), note=_note(d),
    )  # fmt: skip


def default_comparisons(table: ResultTable) -> list[tuple[str, str, Block]]:
    """The fixed list, plus every other adapted network against 2-Pred in both blocks. Oracles
    (trained with ground truth) are upper bounds, not methods to test against."""
    out = list(COMPARISONS)
    known = {x for c in COMPARISONS for x in c[:2]} | {"1-Pred", "URMA (last)", "3-FT"}
    for block in (ADAPTATION, GENERALIZATION):
        for m in table.methods(block):
            if m not in known and not table.is_pse(m) and m not in table.oracles:
                out.append((m, "2-Pred", block))
    return out


def compare_all(table: ResultTable, comparisons=None) -> list[Comparison]:
    """Every comparison and metric present, with Holm's correction over all of them."""
    comparisons = comparisons or default_comparisons(table)
    out = []
    for a, b, block in comparisons:
        for metric in METRICS:
            c = compare(table, a, b, block, metric)
            if c is not None:
                out.append(c)
    for c, adjusted in zip(out, holm([c.p for c in out]), strict=True):
        c.p_holm = float(adjusted)
    return out


def to_frame(comparisons: list[Comparison]) -> pd.DataFrame:
    frame = pd.DataFrame([asdict(c) for c in comparisons])
    if not frame.empty:
        frame.insert(frame.columns.get_loc("n"), "unit", UNIT)
    return frame


def _seeds_text(comparisons: list[Comparison]) -> str:
    seeds = sorted({c.seeds for c in comparisons})
    if seeds == [1]:
        return "one seed per scene"
    return f"the {'/'.join(map(str, seeds))} seeds of a scene averaged first, not counted as units"


def to_markdown(comparisons: list[Comparison]) -> str:
    header = [
        "A − B", "Block", "Metric", "n (scenes)", "A", "B", "Δ (pp)", "95% CI", "W/T/L",
        "p", "p (Holm)", "Note",
    ]  # fmt: skip
    rows = [
        [
            f"{c.a} − {c.b}", c.block, METRICS[c.metric], str(c.n), f"{c.mean_a:.1f}",
            f"{c.mean_b:.1f}", f"{c.diff:+.2f}", f"[{c.ci_low:+.2f}, {c.ci_high:+.2f}]",
            f"{c.wins}/{c.ties}/{c.losses}", f"{c.p:.3g}", f"{c.p_holm:.3g}", c.note,
        ]  # fmt: skip
        for c in comparisons
    ]
    if not rows:
        return "No pair of compared methods is present in this run.\n"
    shared = ""
    if len({c.note for c in comparisons}) == 1 and comparisons[0].note:
        shared = f" Every row: {comparisons[0].note}."
        for row in rows:
            row[-1] = ""
    n = sorted({c.n for c in comparisons})
    intro = (
        f"Unit: the scene (n = {'/'.join(map(str, n))} scenes; {_seeds_text(comparisons)}). "
        "Δ = mean over scenes of A − B in percentage points; 95% CI: paired t-interval over "
        "scenes; W/T/L: scenes where A wins/ties/loses at one decimal; p: exact two-sided "
        "sign-flip test over scenes (all 2^n sign patterns); p (Holm): Holm's correction over "
        f"the {len(rows)} comparisons of this table.{shared}\n\n"
    )
    return intro + markdown_table(header, rows, "lllrrrrrrrrl")
