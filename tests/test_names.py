"""The paper's column names are made from what a measurement is, in the report only; the
committed reference reports regenerate byte for byte from their metrics.csv."""

from pathlib import Path

import pandas as pd
import pytest

from scenecl.benchmark.pipeline.measurement import GROUND_TRUTH, PRED, PRETRAINED, PSE
from scenecl.benchmark.report.names import display_name, from_legacy, with_display_names
from scenecl.benchmark.report.sources import from_results
from scenecl.benchmark.report.writer import write_report
from scenecl.strategies import LAST, ORACLE_BEST_EPOCH, StrategySpec

RESULTS = Path(__file__).resolve().parents[1] / "results"
RUNS = sorted(p.parent.name for p in RESULTS.glob("*/metrics.csv"))


@pytest.mark.parametrize("measured, name", [
    ((PRETRAINED, 0, PRED, LAST), "1-Pred"),
    ((PRETRAINED, 0, PSE, LAST), "1-Pse"),
    ((GROUND_TRUTH, 0, PSE, LAST), "GT-Pse"),
    (("replay", 1, PRED, LAST), "2-Pred"),
    (("replay", 1, PSE, LAST), "2-Pse"),
    (("replay", 2, PRED, LAST), "3-Pred"),
    (("replay", 2, PSE, LAST), "3-Pse"),
    (("finetune", 1, PRED, LAST), "2-FT"),
    (("finetune", 2, PRED, LAST), "3-FT"),
    (("finetune", 1, PSE, LAST), "2-Pse (finetune)"),
    (("urma", 1, PRED, ORACLE_BEST_EPOCH), "URMA"),
    (("urma", 1, PRED, LAST), "URMA (last)"),
    (("avalanche:LwF", 1, PRED, LAST), "2-LwF"),
    (("avalanche:EWC", 2, PSE, LAST), "3-Pse (EWC)"),
    (("mylab.nowhere:make_x", 1, PRED, LAST), "2-x"),  # a factory not importable here
])  # fmt: skip
def test_display_names(measured, name):
    assert display_name(*measured) == name


def test_a_spec_names_its_columns(monkeypatch):
    spec = StrategySpec("mine", "x:y", label="Mine", map_rounds=False,
                        selections=(LAST, ORACLE_BEST_EPOCH))
    monkeypatch.setattr("scenecl.benchmark.report.names._spec", lambda s: spec)
    assert display_name("mine", 1, PRED, LAST) == "Mine"
    assert display_name("mine", 1, PRED, ORACLE_BEST_EPOCH) == "Mine (oracle-best-epoch)"


@pytest.mark.parametrize("run", RUNS)
def test_legacy_metrics_keep_their_names(run):
    """metrics.csv written before the kind column: converted, the names are those it had."""
    df = pd.read_csv(RESULTS / run / "metrics.csv")
    if "kind" in df.columns:
        pytest.skip("written with kinds: nothing to convert")
    named = with_display_names(from_legacy(df).drop(columns="method"))
    assert named["method"].tolist() == df["method"].tolist()


@pytest.mark.parametrize("run", RUNS)
def test_committed_reports_regenerate_from_their_metrics(run, tmp_path):
    assert RUNS, "no committed results"
    report = write_report(from_results(RESULTS, run), tmp_path)
    compared = 0
    for f in report.files:
        if f.suffix in (".md", ".csv", ".tex") and (RESULTS / run / f.name).is_file():
            assert f.read_text() == (RESULTS / run / f.name).read_text(), f.name
            compared += 1
    assert compared >= 6
