"""Paired comparisons of methods over the units scene × seed.

For each pair (A, B) in a block and metric: the mean difference A − B in percentage points, a
percentile bootstrap 95% confidence interval of that mean (resampling the paired units), the
wins/ties/losses of A, and the two-sided Wilcoxon signed-rank p-value (exact for small n
without ties). With n paired units the smallest two-sided p the exact test can give is
2 / 2^n, so below 6 units it can never reach 0.05: such rows say so. The paper calls its
differences "not significant" without a test; this is the test.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from scenecl.benchmark.report.tables import (
    ADAPTATION,
    AVG,
    GENERALIZATION,
    METRICS,
    ResultTable,
    markdown_table,
)

MIN_UNITS = 6  # smallest n at which the exact two-sided test can reach p < 0.05
BOOTSTRAP_SAMPLES = 10_000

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
    n: int
    mean_a: float
    mean_b: float
    diff: float
    ci_low: float
    ci_high: float
    wins: int
    ties: int
    losses: int
    p: float
    note: str = ""


def bootstrap_ci(
    d: np.ndarray, level: float = 0.95, samples: int = BOOTSTRAP_SAMPLES, seed: int = 0
) -> tuple[float, float]:
    """Percentile bootstrap CI of the mean of ``d`` (all resamples drawn at once)."""
    d = np.asarray(d, float)
    if d.size == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(seed)
    means = d[rng.integers(0, d.size, size=(samples, d.size))].mean(axis=1)
    tail = 100 * (1 - level) / 2
    lo, hi = np.percentile(means, [tail, 100 - tail])
    return float(lo), float(hi)


def wilcoxon_p(d: np.ndarray) -> tuple[float, str]:
    """Two-sided Wilcoxon signed-rank p of paired differences, and a note on its validity."""
    from scipy.stats import wilcoxon

    d = np.asarray(d, float)
    nonzero = int(np.count_nonzero(d))
    if nonzero == 0:
        return 1.0, "all differences are zero"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # scipy warns on small n; the note below says it
        p = float(wilcoxon(d).pvalue)
    if nonzero < MIN_UNITS:
        return p, (
            f"n = {nonzero} non-zero pairs is too few for a meaningful test: the smallest "
            f"attainable p is {2.0 ** (1 - nonzero):.3g}"
        )
    return p, ""


def paired_values(table: ResultTable, a: str, b: str, block, metric: str) -> pd.DataFrame:
    """Per scene × seed, the values of A and B (units where both exist)."""
    v = table.values
    v = v[(v["block"] == block.name) & (v["metric"] == metric) & (v["row"] != AVG)]
    wide = v[v["method"].isin([a, b])].pivot_table(
        index=["row", "seed"], columns="method", values="value", aggfunc="mean"
    )
    if a not in wide.columns or b not in wide.columns:
        return pd.DataFrame(columns=["row", "seed", "a", "b"])
    return wide[[a, b]].dropna().reset_index().rename(columns={a: "a", b: "b"})


def is_seed_free(pairs: pd.DataFrame) -> bool:
    """Both methods give the same value for every seed of every scene (e.g. 1-Pred vs 1-Pse:
    neither depends on an adaptation seed), and there is more than one seed."""
    if pairs.empty or pairs["seed"].nunique() < 2:
        return False
    per_row = pairs.groupby("row")[["a", "b"]].nunique()
    return bool((per_row <= 1).all().all())


def compare(table: ResultTable, a: str, b: str, block, metric: str) -> Comparison | None:
    pairs = paired_values(table, a, b, block, metric)
    if pairs.empty:
        return None
    seed_free = is_seed_free(pairs)
    if seed_free:  # repeated seeds would only copy each scene's pair
        pairs = pairs.drop_duplicates("row")
    d = (pairs["a"] - pairs["b"]).to_numpy(float)
    shown = np.round(d, 1)  # a tie is a difference that vanishes at the displayed precision
    lo, hi = bootstrap_ci(d)
    p, note = wilcoxon_p(d)
    if seed_free:
        note = "; ".join(x for x in ("one unit per scene: neither method depends on the seed",
                                     note) if x)  # fmt: skip
    return Comparison(
        a=a, b=b, block=block.name, metric=metric, n=len(d), mean_a=float(pairs["a"].mean()),
        mean_b=float(pairs["b"].mean()), diff=float(d.mean()), ci_low=lo, ci_high=hi,
        wins=int((shown > 0).sum()), ties=int((shown == 0).sum()),
        losses=int((shown < 0).sum()), p=p, note=note,
    )  # fmt: skip


def default_comparisons(table: ResultTable) -> list[tuple[str, str, object]]:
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
    comparisons = comparisons or default_comparisons(table)
    out = []
    for a, b, block in comparisons:
        for metric in METRICS:
            c = compare(table, a, b, block, metric)
            if c is not None:
                out.append(c)
    return out


def to_frame(comparisons: list[Comparison]) -> pd.DataFrame:
    return pd.DataFrame([asdict(c) for c in comparisons])


def to_markdown(comparisons: list[Comparison]) -> str:
    header = [
        "A − B", "Block", "Metric", "n", "A", "B", "Δ (pp)", "95% CI", "W/T/L", "Wilcoxon p",
        "Note",
    ]  # fmt: skip
    rows = [
        [
            f"{c.a} − {c.b}", c.block, METRICS[c.metric], str(c.n), f"{c.mean_a:.1f}",
            f"{c.mean_b:.1f}", f"{c.diff:+.2f}", f"[{c.ci_low:+.2f}, {c.ci_high:+.2f}]",
            f"{c.wins}/{c.ties}/{c.losses}", f"{c.p:.3g}", c.note,
        ]  # fmt: skip
        for c in comparisons
    ]
    intro = (
        "Paired over scene × seed units. Δ = mean of A − B in percentage points; 95% CI: "
        f"percentile bootstrap ({BOOTSTRAP_SAMPLES} resamples of the units); W/T/L: units where "
        "A wins/ties/loses at one decimal; p: two-sided Wilcoxon signed-rank test.\n\n"
    )
    if not rows:
        return intro + "No pair of compared methods is present in this run.\n"
    return intro + markdown_table(header, rows, "lllrrrrrrrl")
