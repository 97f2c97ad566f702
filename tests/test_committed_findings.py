"""The committed findings tables against a recomputation from their own ``metrics.csv`` with
pandas and scipy alone (none of the report's code): 1-Pse − 1-Pred on each scene's test frames,
the seeds averaged within each scene, a paired t-interval over the scenes. The held-out
benchmark's interval is as narrow as its preset promises: a half-width of at most 2 points."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

RESULTS = Path(__file__).resolve().parents[1] / "results"
FINDING = "1-Pse > 1-Pred (Adaptation, accuracy)"
RUNS = sorted(p.parent.name for p in RESULTS.glob("*/findings.csv")
              if FINDING in pd.read_csv(p)["finding"].tolist())
HELD_OUT = "synthetic-full"
MAX_HALF_WIDTH = 2.0  # points


def pse_minus_pred(metrics: pd.DataFrame) -> pd.Series:
    """Per scene, in points: the pre-trained network's pseudo-labels − its predictions on the
    scene's own test frames, each a mean over the scene's seeds."""
    rows = metrics[(metrics["strategy"] == "pretrained") & (metrics["round"] == 0)
                   & (metrics["stream"] == "test") & (metrics["eval_scene"] == metrics["scene"])]
    by = rows.pivot_table(index=["scene", "seed"], columns="kind", values="accuracy")
    return 100 * (by["pse"] - by["pred"]).groupby("scene").mean()


def t_interval(d: pd.Series) -> tuple[float, float, float]:
    half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / np.sqrt(len(d))
    return d.mean(), d.mean() - half, d.mean() + half


def test_there_are_findings_to_check():
    assert "synthetic" in RUNS


@pytest.mark.parametrize("run", RUNS)
def test_the_first_finding_is_its_metrics_recomputed(run):
    d = pse_minus_pred(pd.read_csv(RESULTS / run / "metrics.csv"))
    row = pd.read_csv(RESULTS / run / "findings.csv").set_index("finding").loc[FINDING]
    assert row["n"] == len(d) and "over scenes" in row["unit"]
    assert np.allclose([row["measured"], row["lo"], row["hi"]], t_interval(d), atol=0.006)


@pytest.mark.skipif(not (RESULTS / HELD_OUT / "metrics.csv").is_file(),
                    reason=f"results/{HELD_OUT} is not committed")
def test_the_held_out_benchmark_reaches_its_precision():
    d = pse_minus_pred(pd.read_csv(RESULTS / HELD_OUT / "metrics.csv"))
    mean, lo, hi = t_interval(d)
    assert len(d) >= 24 and (hi - lo) / 2 <= MAX_HALF_WIDTH, (len(d), mean, lo, hi)
