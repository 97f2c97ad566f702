"""`scenecl report --versus`: a run's findings against a baseline run of the same scenes, paired
by scene over the seeds both measured, on hand-made metrics whose numbers can be checked by hand
(tests/test_report.py's)."""

import numpy as np
import pandas as pd
import pytest
from test_report import S, metrics_frame, write_run

from scenecl.benchmark.cli import main
from scenecl.benchmark.report import findings, tables, versus

ROUNDS = "2-Pred > 1-Pred (Adaptation, accuracy)"
FORGETTING = next(c.finding for c in findings.CLAIMS if c.finding.startswith("little forgetting"))
T_975_1 = 12.706204736174707  # t quantile, 1 degree of freedom (2 scenes)


def variant_metrics() -> pd.DataFrame:
    """Seed 0 of the hand-made run, its 2-Pred 2 points better on scene_a's test frames and 4 on
    scene_b's; the rest as the baseline's."""
    m = metrics_frame(seeds=(0,))
    two_pred = (m["method"] == "2-Pred") & (m["stream"] == "test")
    m.loc[two_pred & (m["scene"] == S[0]), "accuracy"] += 0.02
    m.loc[two_pred & (m["scene"] == S[1]), "accuracy"] += 0.04
    return m


def table(m: pd.DataFrame) -> tables.ResultTable:
    return tables.build_table(tables.check_metrics(m, "hand"), scenes=list(S), title="hand")


def test_each_finding_is_paired_by_scene_over_the_seeds_both_runs_measured():
    rows = {r.finding: r for r in versus.versus(table(variant_metrics()),
                                                table(metrics_frame(seeds=(0, 1))))}
    r = rows[ROUNDS]
    # 2-Pred − 1-Pred at seed 0: variant 12 and 10 points, baseline 10 and 6: Δ 2 and 4
    assert (r.variant, r.baseline, r.delta) == pytest.approx((11.0, 8.0, 3.0))
    assert (r.n, r.seeds, r.unit) == (2, 1, "pp")
    assert (r.lo, r.hi) == pytest.approx((3 - T_975_1, 3 + T_975_1))  # sd of (2, 4) is √2
    assert r.p == pytest.approx(0.5)  # sign flips of (2, 4): |Σ| ≥ 6 in 2 of 4
    # Gen. 2-Pred − 1-Pred is unchanged: with the baseline's seed 1 (−4, −3) pooled in, the
    # baseline would read −3 and the variant seem 0.5 points better
    f = rows[FORGETTING]
    assert (f.baseline, f.delta, f.p) == pytest.approx((-2.5, 0.0, 1.0))
    gt = rows[next(c.finding for c in findings.CLAIMS if c.kind == "level")]
    assert gt.unit == "%" and gt.variant == pytest.approx(87.5) and gt.delta == 0
    ps = np.array([r.p for r in rows.values()])
    holm = np.array([r.p_holm for r in rows.values()])
    assert (holm >= ps).all() and holm.max() <= 1.0


def test_findings_measured_by_one_run_only_are_left_out():
    base = metrics_frame(seeds=(0,))
    no_urma = variant_metrics()
    no_urma = no_urma[no_urma["strategy"] != "urma"]
    names = [r.finding for r in versus.versus(table(no_urma), table(base))]
    assert ROUNDS in names and not any("URMA" in n for n in names)
    assert "share no scene" in versus.to_markdown([], "a", "b")


def test_cli_writes_versus_beside_the_report_and_refuses_bad_names(tmp_path, capsys):
    write_run(tmp_path, "base")
    folder = write_run(tmp_path, "epochs24")
    variant_metrics().to_csv(folder / "metrics.csv", index=False)
    results = str(tmp_path / "results")
    assert main(["report", "--run", "epochs24", "--versus", "base",
                 "--results-dir", results]) == 0
    printed = capsys.readouterr().out
    assert "## Run epochs24 against run base" in printed
    assert "n = 2 scenes that both runs measured; 1 seed(s) per scene" in printed
    csv = pd.read_csv(folder / "versus.csv").set_index("finding")
    assert csv.loc[ROUNDS, "delta"] == pytest.approx(3.0)
    assert (folder / "versus.md").is_file() and (folder / "table.md").is_file()
    for argv, message in (
        (["--run", "base", "--versus", "base"], "--versus base: name a run other than --run"),
        (["--versus", "base"], "--versus needs --run"),
        (["--run", "base", "--versus", "nosuch"], "runs there: base, epochs24"),
    ):
        assert main(["report", *argv, "--results-dir", results]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
