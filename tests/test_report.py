"""`scenecl report`: tables, marks, LaTeX structure, statistics, cost, sequential summaries,
figures and the CLI, on small hand-made metrics tables whose numbers can be checked by hand."""

import re
import subprocess
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import scipy.stats
import yaml

from scenecl.benchmark.cli import main
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.report import (
    cost,
    findings,
    headline,
    paper,
    plots,
    sequential,
    stats,
    tables,
)
from scenecl.benchmark.report.sources import RunData, from_results
from scenecl.benchmark.report.writer import write_report
from scenecl.mapping.nyu40 import PALETTE

# the paper's LaTeX source, next to the repository: <repo root>/../shared/paper/
ROOT = Path(__file__).resolve().parents[1]
PAPER = Path("shared") / "paper" / "frey2022_continual_adaptation_2d3d.tex"


def paper_candidates() -> list[Path]:
    """``../shared`` beside the project root; for a clone of a local checkout (a CI-style fresh
    clone), also beside the checkout it was cloned from."""
    found = [(ROOT / ".." / PAPER).resolve()]
    origin = subprocess.run(["git", "-C", str(ROOT), "remote", "get-url", "origin"],
                            capture_output=True, text=True, timeout=10).stdout.strip()
    if origin and Path(origin).is_dir():
        found.append((Path(origin) / ".." / PAPER).resolve())
    return found


def read_paper_tex() -> str:
    for path in paper_candidates():
        if path.is_file():
            return path.read_text()
    looked = ", ".join(map(str, paper_candidates()))
    pytest.fail(f"the paper's LaTeX source is missing: looked for {looked}")


# method → (strategy, round, selection, {(stream, scene): (acc seed 0, acc seed 1)}); mIoU = acc/2
S = ("scene_a", "scene_b")
SPEC = {
    "1-Pred": ("pretrained", 0, "last", {
        ("test", S[0]): (0.50, 0.52), ("test", S[1]): (0.40, 0.44),
        ("pretrain_test", S[0]): (0.70, 0.70), ("pretrain_test", S[1]): (0.70, 0.70)}),
    "1-Pse": ("pretrained", 0, "last", {
        ("test", S[0]): (0.55, 0.57), ("test", S[1]): (0.41, 0.41),
        ("adapt", S[0]): (0.60, 0.62), ("adapt", S[1]): (0.50, 0.50)}),
    "GT-Pse": ("pretrained", 0, "last", {
        ("test", S[0]): (0.90, 0.90), ("test", S[1]): (0.85, 0.85)}),
    "2-FT": ("finetune", 1, "last", {
        ("test", S[0]): (0.58, 0.60), ("test", S[1]): (0.44, 0.44),
        ("pretrain_test", S[0]): (0.50, 0.52), ("pretrain_test", S[1]): (0.48, 0.48)}),
    "2-Pred": ("replay", 1, "last", {
        ("test", S[0]): (0.60, 0.62), ("test", S[1]): (0.46, 0.50),
        ("pretrain_test", S[0]): (0.68, 0.66), ("pretrain_test", S[1]): (0.67, 0.67)}),
    "2-Pse": ("replay", 2, "last", {
        ("test", S[0]): (0.61, 0.61), ("test", S[1]): (0.41, 0.41)}),  # ties 1-Pse on scene_b
    "URMA": ("urma", 1, "oracle-best-epoch", {
        ("test", S[0]): (0.55, 0.55), ("test", S[1]): (0.47, 0.49),
        ("pretrain_test", S[0]): (0.60, 0.60), ("pretrain_test", S[1]): (0.60, 0.60)}),
    "2-LwF": ("avalanche:LwF", 1, "last", {
        ("test", S[0]): (0.57, 0.57), ("test", S[1]): (0.45, 0.45),
        ("pretrain_test", S[0]): (0.65, 0.65), ("pretrain_test", S[1]): (0.69, 0.69)}),
    "2-Pse (finetune)": ("finetune", 2, "last", {
        ("test", S[0]): (0.52, 0.52), ("test", S[1]): (0.40, 0.40)}),
}  # fmt: skip
COST = {  # strategy → (wall_s, grad_steps, samples_seen, peak_rss_mb, memory_bytes)
    "finetune": (100.0, 50, 400, 900.0, 0),
    "replay": (120.0, 50, 500, 950.0, 2**20),
    "urma": (80.0, 40, 320, 800.0, 0),
    "avalanche:LwF": (110.0, 50, 400, 910.0, 0),
}


def metrics_frame(seeds=(0, 1)) -> pd.DataFrame:
    rows = []
    for method, (strategy, rnd, selection, cells) in SPEC.items():
        for (stream, scene), accs in cells.items():
            for seed in seeds:
                acc = accs[seed]
                c = COST.get(strategy) if rnd == 1 else None
                rows.append({
                    "run": "hand", "protocol": "independent", "seed": seed,
                    "strategy": strategy, "scene": scene, "round": rnd, "step": 0,
                    "method": method, "selection": selection, "stream": stream,
                    "eval_scene": "pretrain" if stream == "pretrain_test" else scene,
                    "accuracy": acc, "miou": acc / 2, "mean_class_accuracy": acc,
                    "coverage": 1.0, "pixels": 1000,
                    "train_frames": 40 if scene == S[0] else 20,
                    "test_frames": 10 if scene == S[0] else 5,
                    "wall_s": c[0] if c else 5.0, "grad_steps": c[1] if c else np.nan,
                    "samples_seen": c[2] if c else np.nan, "peak_rss_mb": c[3] if c else 700.0,
                    "memory_bytes": c[4] if c else np.nan,
                })  # fmt: skip
    return pd.DataFrame(rows)


@pytest.fixture(scope="module")
def table():
    return tables.build_table(metrics_frame(), scenes=list(S), title="hand")


# -- table values ------------------------------------------------------------------------------


def test_cells_are_percent_means_and_sample_stds_over_seeds(table):
    mean, std, _ = table.cell("accuracy", tables.ADAPTATION, "2-Pred", S[0])
    assert mean == pytest.approx(61.0) and std == pytest.approx(np.sqrt(2))  # 60, 62
    mean, std, _ = table.cell("miou", tables.ADAPTATION, "2-Pred", S[1])
    assert mean == pytest.approx(24.0) and std == pytest.approx(np.std([23, 25], ddof=1))
    # AVG: the scenes' seed means (61, 48) averaged, ± the 95% t half-width over the 2 scenes
    mean, half, _ = table.cell("accuracy", tables.ADAPTATION, "2-Pred", tables.AVG)
    t1 = 12.706204736  # t(0.975, 1 df)
    assert mean == pytest.approx(54.5) and half == pytest.approx(t1 * np.std([61, 48], ddof=1)
                                                                 / np.sqrt(2))
    assert table.cell("accuracy", tables.GENERALIZATION, "1-Pred", tables.AVG)[0] == 70.0
    assert table.frames[S[0]] == (40, 10) and table.frames[S[1]] == (20, 5)
    assert table.rows == [*S, "AVG"]


def test_columns_follow_the_paper_with_extras_in_their_blocks(table):
    adapt = table.methods(tables.ADAPTATION)
    assert adapt == [
        "1-Pred", "1-Pse", "URMA", "2-FT", "2-Pred", "2-Pse", "2-LwF", "2-Pse (finetune)",
        "GT-Pse",
    ]  # fmt: skip
    # pseudo-labels and GT-Pse have no generalization score
    assert table.methods(tables.GENERALIZATION) == ["1-Pred", "URMA", "2-FT", "2-Pred", "2-LwF"]
    assert table.header("URMA") == "URMA (oracle)"


def test_bold_best_network_and_underlined_best_pseudo_label(table):
    def mark(metric, block, method, row):
        return table.cell(metric, block, method, row)[2]

    A, G = tables.ADAPTATION, tables.GENERALIZATION
    assert mark("accuracy", A, "2-Pred", S[0]) == "bold"
    assert mark("accuracy", A, "2-Pse", S[0]) == "underline"  # GT-Pse (90) is not a competitor
    assert mark("accuracy", A, "GT-Pse", S[0]) == ""
    # scene_b: 2-Pred 48.0 beats URMA 48.0? no: a tie at one decimal marks both
    assert mark("accuracy", A, "2-Pred", S[1]) == "bold"
    assert mark("accuracy", A, "URMA", S[1]) == "bold"
    assert mark("accuracy", A, "1-Pse", S[1]) == "underline"  # 41.0 = 41.0: both
    assert mark("accuracy", A, "2-Pse", S[1]) == "underline"
    assert mark("accuracy", A, "2-Pse (finetune)", S[1]) == ""
    # generalization: the un-adapted 1-Pred (70) does not compete; 2-LwF wins on scene_b
    assert mark("accuracy", G, "1-Pred", S[1]) == ""
    assert mark("accuracy", G, "2-LwF", S[1]) == "bold"
    assert mark("accuracy", G, "2-Pred", S[0]) == "bold"
    marks = table.cells["mark"]
    assert set(marks) <= {"", "bold", "underline"}


def test_markdown_formatting(table):
    md = tables.to_markdown(table)
    assert "| **61.0 ± 1.4** |" in md  # 2-Pred, scene_a: bold mean ± std
    assert "<u>61.0 ± 0.0</u>" in md  # 2-Pse, scene_a
    assert "**54.5 ± 82.6**" in md  # 2-Pred AVG: ± the t half-width over 2 scenes
    assert "URMA (oracle)" in md and "Gen. 2-LwF" in md and "2-Pse (finetune)" in md
    assert "mean ± std over its 2 seeds" in md
    assert "95% t-interval (unit: scene, n = 2)" in md
    header = next(line for line in md.splitlines() if line.startswith("| Scene"))
    assert header.count("|") - 1 == 3 + len(table.columns)
    for line in md.splitlines():
        if line.startswith("| scene_a"):
            assert line.count("|") == header.count("|")


def test_one_seed_has_no_spread_in_the_scene_rows():
    t = tables.build_table(metrics_frame(seeds=(0,)), scenes=list(S))
    md = tables.to_markdown(t)
    scene_rows = [line for line in md.splitlines() if line.startswith("| scene_")]
    assert scene_rows and not any("±" in line for line in scene_rows)
    assert all("±" in line for line in md.splitlines() if line.startswith("| **AVG"))
    assert "| **60.0** |" in md and "seed 0" in md


def test_missing_method_cells_are_dashes_and_partial_avg_is_noted():
    df = metrics_frame()
    df = df[~((df["method"] == "2-LwF") & (df["scene"] == S[1]))]
    t = tables.build_table(df, scenes=list(S))
    assert t.cell("accuracy", tables.ADAPTATION, "2-LwF", S[1]) is None
    assert "| – |" in tables.to_markdown(t)
    assert any("2-LwF" in n and "fewer" in n for n in t.notes)


def test_csv_is_plain_numbers(table, tmp_path):
    out = tables.to_csv(table, tmp_path / "t.csv")
    back = pd.read_csv(tmp_path / "t.csv")
    assert len(back) == 2 * 3 and list(back["scene"][:3]) == [*S, "AVG"]
    row = back[(back["metric"] == "accuracy") & (back["scene"] == "AVG")].iloc[0]
    assert row["Adaptation:2-Pred"] == pytest.approx(54.5)
    assert np.isnan(row["Adaptation:2-Pred:std"])  # the spread over seeds is a scene row's
    assert row["Adaptation:2-Pred:ci95"] == pytest.approx(82.5903, abs=1e-4)
    first = back[(back["metric"] == "accuracy") & (back["scene"] == S[0])].iloc[0]
    assert first["Adaptation:2-Pred:std"] == pytest.approx(np.sqrt(2), abs=1e-4)
    assert row["Generalization:2-LwF"] == pytest.approx(67.0)
    assert back["train_frames"].iloc[0] == 40 and np.isnan(row["train_frames"])
    assert list(out.columns) == list(back.columns)
    numeric = back.drop(columns=["metric", "scene"])
    assert all(np.issubdtype(t, np.number) for t in numeric.dtypes)


def test_bad_metrics_are_user_errors():
    with pytest.raises(UserError, match="missing column.*miou"):
        tables.build_table(metrics_frame().drop(columns="miou"))
    bad = metrics_frame()
    bad.loc[0, "accuracy"] = 61.0  # a percentage where a fraction belongs
    with pytest.raises(UserError, match=r"fraction in \[0, 1\]"):
        tables.build_table(bad)


# -- LaTeX -------------------------------------------------------------------------------------


def _brace_balance_ok(tex: str) -> bool:
    depth = 0
    for ch in re.sub(r"\\[{}]", "", tex):
        depth += {"{": 1, "}": -1}.get(ch, 0)
        if depth < 0:
            return False
    return depth == 0


def _split_cells(row: str) -> list[str]:
    """Split a tabular row on unescaped & (outside braces)."""
    cells, depth, cur, prev = [], 0, "", ""
    for ch in row:
        if ch == "{" and prev != "\\":
            depth += 1
        elif ch == "}" and prev != "\\":
            depth -= 1
        if ch == "&" and prev != "\\" and depth == 0:
            cells.append(cur)
            cur = ""
        else:
            cur += ch
        prev = ch
    return [*cells, cur]


def check_latex_structure(tex: str) -> int:
    """Asserts the fragment is well formed; returns the number of columns."""
    assert _brace_balance_ok(tex)
    spec = re.search(r"\\begin\{tabular\}\{([a-z]+)\}", tex).group(1)
    ncol = len(spec)
    body = tex.split(r"\toprule", 1)[1].split(r"\end{tabular}", 1)[0]
    rows = [r for r in body.split(r"\\")[:-1] if r.strip()]
    assert len(rows) >= 4
    for row in rows:
        row = re.sub(r"\\(cmidrule|midrule)(\{[^}]*\})?", "", row)
        spans = [
            int(m.group(1)) if (m := re.search(r"\\multicolumn\{(\d+)\}", c)) else 1
            for c in _split_cells(row)
        ]
        assert sum(spans) == ncol, (sum(spans), ncol, row[:80])
    for a, z in re.findall(r"\\cmidrule\{(\d+)-(\d+)\}", tex):
        assert 1 <= int(a) <= int(z) <= ncol
    assert tex.count(r"\toprule") == 1 and tex.count(r"\bottomrule") == 1
    assert tex.count(r"\begin{table*}") == tex.count(r"\end{table*}") == 1
    return ncol


def test_latex_has_balanced_braces_and_the_right_column_count(table):
    tex = tables.to_latex(table)
    ncol = check_latex_structure(tex)
    n_adapt = len(table.methods(tables.ADAPTATION))
    n_gen = len(table.methods(tables.GENERALIZATION))
    assert ncol == 4 + 1 + (2 * n_adapt - 1) + 1 + n_gen  # the paper's spacer columns
    assert r"\multirow{3}{*}{\rotatebox{90}{accuracy}}" in tex
    assert r"\multirow{3}{*}{\rotatebox{90}{mIoU}}" in tex
    assert r"\textbf{61.0}{\scriptsize$\pm$1.4}" in tex
    assert r"\underline{61.0}" in tex
    assert r"scene\_a" in tex and "scene_a" not in tex.replace(r"scene\_a", "")
    assert rf"\multicolumn{{{2 * n_adapt - 1}}}{{c}}{{Adaptation}}" in tex
    assert rf"\cmidrule{{2-{ncol}}}" in tex


def test_latex_of_the_published_table_matches_the_paper_layout():
    tex = tables.to_latex(paper.paper_table())
    assert check_latex_structure(tex) == 28  # as the paper's \begin{tabular}{cllllcrc...}
    assert r"\cmidrule{3-4} \cmidrule{6-22} \cmidrule{24-28}" in tex
    assert r"\multirow{6}{*}{\rotatebox{90}{accuracy}}" in tex


# -- the paper's numbers -----------------------------------------------------------------------


def test_published_numbers_have_the_papers_averages():
    v = paper.published_values()
    assert len(v) == 2 * 6 * (9 + 5)
    scenes = v[v["row"] != "AVG"].groupby(["block", "metric", "method"])["value"].mean()
    avg = v[v["row"] == "AVG"].set_index(["block", "metric", "method"])["value"]
    # the published AVG is the mean of the published cells up to rounding
    assert (scenes - avg).abs().max() < 0.16
    t = paper.paper_table()
    mean, std, mark = t.cell("accuracy", "Adaptation", "2-Pred", "AVG")
    assert mean == 56.6 and np.isnan(std) and mark == "bold"


def latex_table_cells() -> tuple[list[dict], dict[str, tuple[float, float]]]:
    """Table tab:verify as parsed from the paper's LaTeX source: one dict per cell (metric, row,
    block, method, value, the paper's mark) and the Train/Test frames of each scene."""
    body = read_paper_tex().split(r"\label{tab:verify}")[0].rsplit(r"\begin{tabular}", 1)[1]
    lines = [ln for ln in body.split(r"\\") if re.search(r"\d+\.\d", ln)]
    assert len(lines) == 12
    methods = [("Adaptation", m) for m in paper.ADAPTATION_METHODS] + [
        ("Generalization", m) for m in paper.GENERALIZATION_METHODS
    ]
    out, frames = [], {}
    for k, line in enumerate(lines):
        metric = "accuracy" if k < 6 else "miou"
        line = re.sub(r"\\(cmidrule|midrule|bottomrule)(\{[^}]*\})?", "", line)
        cells = [c.strip() for c in _split_cells(line) if c.strip() and "multirow" not in c]
        row = "AVG" if "AVG" in cells[0] else cells[0]
        assert len(cells) == 3 + len(methods), (metric, row)
        if row != "AVG":
            frames[row] = (float(cells[1]), float(cells[2]))
        for (block, m), c in zip(methods, cells[3:], strict=True):
            out.append({
                "metric": metric, "row": row, "block": block, "method": m,
                "value": float(re.fullmatch(r"\D*(\d+\.\d)\D*", c).group(1)),
                "mark": "bold" if "textbf" in c else "underline" if "underline" in c else "",
            })  # fmt: skip
    return out, frames


def test_transcription_and_marks_against_the_papers_latex():
    t = paper.paper_table()
    differ = []
    for c in latex_table_cells()[0]:
        metric, row, block, m = c["metric"], c["row"], c["block"], c["method"]
        value, theirs = c["value"], c["mark"]
        mean, _, ours = t.cell(metric, block, m, row)
        assert mean == value, (metric, row, block, m)
        if ours != theirs:
            differ.append((metric, row, block, m, theirs, ours))
    # our rules reproduce every mark of the paper but these, where its marks are not the
    # row's best (or missing): documented in benchmark/report/paper.py
    assert sorted(differ) == sorted([
        ("miou", "1", "Adaptation", "2-Pse", "", "underline"),
        ("miou", "4", "Adaptation", "1-Pse", "", "underline"),
        ("miou", "4", "Adaptation", "2-Pse", "underline", ""),
        ("miou", "4", "Generalization", "URMA", "", "bold"),
        ("miou", "4", "Generalization", "2-Pred", "bold", ""),
    ])  # fmt: skip


COMPARED = r"(\d+\.\d) / (\d+\.\d) \(([+-]\d+\.\d)\)"  # "ours / paper (Δ)"


def test_comparison_with_the_paper():
    # benchmark/report/paper.py against the numbers of the paper's LaTeX table: the same cells,
    # the same values, and the same frames per scene (a typo in paper.py fails here).
    cells, frames = latex_table_cells()
    keys = ["block", "metric", "method", "row"]
    latex = pd.DataFrame(cells).drop(columns="mark").assign(seed=0)
    published = paper.published_values()
    assert len(latex) == len(published) == 2 * 6 * (9 + 5)
    both = published.merge(
        latex, on=[*keys, "seed"], how="outer", suffixes=("_py", "_tex"), indicator=True
    )
    assert (both["_merge"] == "both").all(), both[both["_merge"] != "both"]
    wrong = both[both["value_py"] != both["value_tex"]]
    assert wrong.empty, wrong[[*keys, "value_py", "value_tex"]]
    assert paper.FRAMES == {s: (int(a), int(b)) for s, (a, b) in frames.items()}
    # the side-by-side comparison of a table read from the LaTeX with paper.py: no difference
    # anywhere, and a one-point change in one cell shows up in that cell only
    md = paper.comparison_markdown(
        tables.ResultTable(values=latex, scenes=list(paper.SCENES), blocks=tables.PAPER_BLOCKS)
    )
    assert md.count("### ") == 4
    assert "| 1 | 61.7 / 61.7 (+0.0) |" in md
    pairs = re.findall(COMPARED, md)
    assert len(pairs) == len(latex)
    assert all(a == b and d == "+0.0" for a, b, d in pairs), pairs
    one = (latex["block"] == "Adaptation") & (latex["metric"] == "accuracy")
    one &= (latex["method"] == "2-FT") & (latex["row"] == "3")
    assert one.sum() == 1
    bumped = latex.assign(value=latex["value"] + one)
    md = paper.comparison_markdown(
        tables.ResultTable(values=bumped, scenes=list(paper.SCENES), blocks=tables.PAPER_BLOCKS)
    )
    changed = [p for p in re.findall(COMPARED, md) if p[2] != "+0.0"]
    assert changed == [("40.8", "39.8", "+1.0")]


# -- statistics --------------------------------------------------------------------------------


def test_sign_flip_p_is_exact_against_enumeration():
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 9, 12):
        d = np.round(rng.normal(1, 3, n), 1)
        signs = np.array(np.meshgrid(*[[-1, 1]] * n)).reshape(n, -1).T
        brute = np.mean(np.abs(signs @ np.abs(d)) >= abs(d.sum()) - 1e-9)
        assert stats.sign_flip_p(d) == pytest.approx(brute), n
    assert stats.sign_flip_p(np.arange(1.0, 6)) == pytest.approx(2 / 2**5)  # all positive
    assert stats.sign_flip_p(np.arange(1.0, 25)) == pytest.approx(2 / 2**24)  # n = 24, exact
    assert stats.sign_flip_p(np.zeros(4)) == 1.0
    # 24 scenes, one against: |sum| ≥ observed for the patterns flipping at most the smallest
    d = np.r_[np.full(23, 2.0), -1.0]
    assert stats.sign_flip_p(d) < 1e-5


def test_t_interval_and_holm_on_hand_checkable_cases():
    lo, hi = stats.t_interval([1.0, 2, 3, 4, 5, 6])
    half = 2.5705818366 * np.std([1, 2, 3, 4, 5, 6], ddof=1) / np.sqrt(6)  # t(0.975, 5)
    assert (lo, hi) == (pytest.approx(3.5 - half), pytest.approx(3.5 + half))
    assert all(np.isnan(stats.t_interval([2.0])))
    adjusted = stats.holm([0.01, 0.04, 0.03, np.nan, 0.5])
    # sorted 0.01, 0.03, 0.04, 0.5 of m = 4: 0.04, 0.09, max(0.09, 0.08), 0.5
    assert adjusted[[0, 2, 1, 4]] == pytest.approx([0.04, 0.09, 0.09, 0.5])
    assert np.isnan(adjusted[3])


def test_paired_comparisons_take_the_scene_as_the_unit(table):
    got = {(c.a, c.b, c.block, c.metric): c for c in stats.compare_all(table)}
    c = got[("2-Pred", "1-Pred", "Adaptation", "accuracy")]
    # per scene, seeds averaged: scene_a (60-50, 62-52) → 10, scene_b (46-40, 50-44) → 6
    assert (c.n, c.seeds) == (2, 2) and c.diff == pytest.approx(8.0)
    assert (c.wins, c.ties, c.losses) == (2, 0, 0)
    half = 12.706204736 * np.std([10, 6], ddof=1) / np.sqrt(2)
    assert (c.ci_low, c.ci_high) == (pytest.approx(8 - half), pytest.approx(8 + half))
    assert c.p == pytest.approx(0.5)  # 2 of the 4 sign patterns reach |16|
    assert "smallest attainable p is 0.5" in c.note
    g = got[("2-Pred", "2-FT", "Generalization", "accuracy")]
    assert g.diff == pytest.approx(np.mean([(18 + 14) / 2, 19]))
    assert ("1-Pse", "1-Pred", "Adaptation", "miou") in got
    assert ("2-LwF", "2-Pred", "Generalization", "accuracy") in got  # extras vs 2-Pred
    assert ("3-Pred", "2-Pred", "Adaptation", "accuracy") not in got  # absent: skipped
    ps = [x.p for x in got.values()]
    assert [x.p_holm for x in got.values()] == pytest.approx(list(stats.holm(ps)))
    md = stats.to_markdown(list(got.values()))
    assert "| 2-Pred − 1-Pred | Adaptation | accuracy | 2 | 54.5 | 46.5 | +8.00 |" in md
    assert "Unit: the scene (n = 2 scenes" in md and "Holm" in md


def test_seeds_are_not_counted_as_replicates():
    """More seeds of the same scenes narrow nothing: n stays the number of scenes."""
    two = tables.build_table(metrics_frame(), scenes=list(S), title="hand")
    df = metrics_frame()
    copies = pd.concat([df.assign(seed=df["seed"] + 2 * k) for k in range(5)], ignore_index=True)
    ten = tables.build_table(copies, scenes=list(S), title="hand")
    for t in (two, ten):
        c = stats.compare(t, "2-Pred", "1-Pred", tables.ADAPTATION, "accuracy")
        assert c.n == 2
    a = stats.compare(two, "2-Pred", "1-Pred", tables.ADAPTATION, "accuracy")
    b = stats.compare(ten, "2-Pred", "1-Pred", tables.ADAPTATION, "accuracy")
    assert (a.ci_low, a.ci_high, a.p) == pytest.approx((b.ci_low, b.ci_high, b.p))
    assert b.seeds == 10


# -- cost --------------------------------------------------------------------------------------


def test_cost_table_per_strategy_and_round():
    c = cost.cost_table(metrics_frame()).set_index(["strategy", "round"])
    r = c.loc[("replay", 1)]
    assert r["jobs"] == 4 and r["methods"] == "2-Pred"  # 2 scenes × 2 seeds
    assert r["wall_s_mean"] == 120.0 and r["wall_s_total"] == 480.0
    assert r["grad_steps_total"] == 200 and r["samples_seen_mean"] == 500
    assert r["memory_bytes_mean"] == 2**20 and r["peak_rss_mb_max"] == 950.0
    assert c.loc[("urma", 1), "methods"] == "URMA"
    assert np.isnan(c.loc[("pretrained", 0), "grad_steps_mean"])
    md = cost.to_markdown(c.reset_index())
    assert "| replay | 1 | 2-Pred | 4 | 120.0 | 8 min 0 s | 50.0 | 200 | 500.0 | 2,000 | 950 | " \
        "1.0 |" in md


def test_cost_is_rounded_alike_in_markdown_and_csv(tmp_path):
    """Half steps per job are not rounded away, a small run's wall time is not 0.0 min, and
    cost.csv has no float noise of its sums."""
    df = metrics_frame()
    replay = df["strategy"] == "replay"
    df.loc[replay, "grad_steps"] = np.where(df.loc[replay, "scene"] == df["scene"].iloc[0], 3, 4)
    df.loc[replay, "wall_s"] = 0.1 + 0.2  # 0.30000000000000004
    table = cost.cost_table(df)
    md = cost.to_markdown(table)
    assert "| replay | 1 | 2-Pred | 4 | 0.3 | 1.2 s | 3.5 | 14 |" in md
    cost.to_csv(table, tmp_path / "cost.csv")
    row = next(r for r in (tmp_path / "cost.csv").read_text().splitlines()
               if r.startswith("replay,1,"))
    assert row.startswith("replay,1,2-Pred,4,0.3,1.2,3.5,14,500.0,2000,")


# -- sequential --------------------------------------------------------------------------------


def sequential_frame() -> pd.DataFrame:
    """R[t, i] for 3 steps: 70 on the scene just trained, 50 before, and `decay` per step after
    (finetune forgets 15 points a step, replay 3). Seed 1 adds 1 point everywhere."""
    rows, scenes = [], ["s0", "s1", "s2"]
    for strategy, decay in (("finetune", 0.15), ("replay", 0.03)):
        for seed in (0, 1):
            for t, trained in enumerate(scenes):
                for i, ev in enumerate(scenes):
                    acc = 0.7 if i == t else (0.7 - decay * (t - i) if i < t else 0.5)
                    rows.append({
                        "strategy": strategy, "seed": seed, "kind": "matrix", "step": t,
                        "trained_scene": trained, "eval_scene": ev, "accuracy": acc + 0.01 * seed,
                        "miou": acc / 2,
                    })  # fmt: skip
            rows.append({"strategy": strategy, "seed": seed, "kind": "bwt", "accuracy": -1.0})
    return pd.DataFrame(rows)


def test_sequential_matrix_and_transfer():
    rows = sequential.matrix_rows(sequential_frame())
    R = sequential.matrix(rows, "finetune", seed=0)
    assert list(R.index) == ["0: s0", "1: s1", "2: s2"] and list(R.columns) == ["s0", "s1", "s2"]
    assert R.loc["2: s2", "s0"] == pytest.approx(40.0)
    s = sequential.transfer_summary(rows).set_index(["strategy", "metric"])
    # BWT = mean(R[2,0] - R[0,0], R[2,1] - R[1,1]) = mean(-30, -15); forgetting is its negative
    assert s.loc[("finetune", "accuracy"), "bwt"] == pytest.approx(-22.5)
    assert s.loc[("finetune", "accuracy"), "forgetting"] == pytest.approx(22.5)
    assert s.loc[("replay", "accuracy"), "bwt"] == pytest.approx(-4.5)
    # after the last step: (64 + 67 + 70) / 3 = 67 with seed 0, 68 with seed 1
    assert s.loc[("replay", "accuracy"), "final_avg"] == pytest.approx(67.5)
    assert s.loc[("replay", "accuracy"), "bwt_std"] == pytest.approx(0.0, abs=1e-9)
    md = sequential.to_markdown(rows)
    assert "| finetune | accuracy | 2 | 3 | -22.5 ± 0.0 | +22.5 ± 0.0 |" in md


def test_sequential_rows_from_metrics_csv():
    rows = []
    for t, trained in enumerate(["s0", "s1"]):
        for ev in ["s0", "s1"]:
            rows.append({"protocol": "sequential", "stream": "test", "method": "2-FT",
                         "strategy": "finetune", "round": 1, "selection": "last", "seed": 0,
                         "step": t,
                         "scene": trained, "eval_scene": ev,
                         "accuracy": 0.5 + 0.1 * (ev == trained),
                         "miou": 0.2})  # fmt: skip
    got = sequential.rows_from_metrics(pd.DataFrame(rows))
    R = sequential.matrix(got, "finetune")
    assert R.loc["0: s0", "s0"] == pytest.approx(60.0) and R.loc["1: s1", "s0"] == pytest.approx(50)
    assert sequential.rows_from_metrics(metrics_frame()) is None  # independent protocol


# -- figures and the CLI -----------------------------------------------------------------------


def _is_png(path: Path) -> bool:
    png = path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    return png and path.stat().st_size > 5000


def test_the_bars_of_many_scenes_wrap_onto_rows_of_the_same_width(tmp_path):
    """5 scenes and AVG fit one row of panels; 13 and AVG take three rows of that width, not a
    figure three times as wide."""
    from PIL import Image

    hand = metrics_frame()

    def figure(n: int) -> tuple[int, int]:
        scenes = [f"scene{k:04d}" for k in range(n)]
        parts = []
        for k, scene in enumerate(scenes):
            part = hand[hand["scene"] == S[k % 2]].copy()
            part["eval_scene"] = part["eval_scene"].replace(S[k % 2], scene)
            parts.append(part.assign(scene=scene))
        table = tables.build_table(pd.concat(parts), scenes=scenes, title="many")
        return Image.open(plots.bar_chart(table, "accuracy", tmp_path / f"bars{n}.png")).size

    (w6, h6), (w14, h14) = figure(5), figure(13)
    assert w14 == w6 and h14 > 2.5 * h6


def test_figures_are_written(table, tmp_path):
    assert _is_png(plots.bar_chart(table, "accuracy", tmp_path / "bars.png"))
    rows = sequential.matrix_rows(sequential_frame())
    m = {s: sequential.matrix(rows, s) for s in ("finetune", "replay")}
    assert _is_png(plots.sequential_heatmap(m, tmp_path / "heat.png", "accuracy (%)"))
    rng = np.random.default_rng(0)
    images = rng.integers(0, 255, (3, 24, 32, 3), dtype=np.uint8)
    labels = rng.integers(0, 41, (3, 24, 32)).astype(np.uint8)
    out = plots.qualitative_figure(images, {"1-Pred": labels, "GT": labels}, tmp_path / "q.png")
    assert _is_png(out)
    with pytest.raises(ValueError, match="label row"):
        plots.qualitative_figure(images, {"1-Pred": labels[:2]}, tmp_path / "bad.png")
    c1, c2 = rng.beta(3, 2, 2000), rng.beta(8, 1.5, 2000)
    assert _is_png(plots.consistency_figure({"1-Pred": c1, "2-Pred": c2}, tmp_path / "c.png"))
    assert _is_png(plots.consistency_figure({"1-Pred": c1}, tmp_path / "one.png"))
    with pytest.raises(ValueError, match="in \\[0, 1\\]"):
        plots.consistency_figure({"1-Pred": c1 * 2, "2-Pred": c2}, tmp_path / "bad.png")


def saved_figures(monkeypatch) -> list:
    """The matplotlib figures saved from now on (as they were when saved)."""
    from matplotlib.figure import Figure

    saved, savefig = [], Figure.savefig

    def keep(fig, *args, **kwargs):
        saved.append(fig)
        return savefig(fig, *args, **kwargs)

    monkeypatch.setattr(Figure, "savefig", keep)
    return saved


def test_the_qualitative_grid_has_a_legend_of_the_classes_shown(tmp_path, monkeypatch):
    saved = saved_figures(monkeypatch)
    images = np.zeros((2, 24, 32, 3), np.uint8)
    pred = np.full((2, 24, 32), 5, np.uint8)  # chair
    pred[:, :4] = 0  # undefined
    gt = np.full((2, 24, 32), 1, np.uint8)  # wall
    plots.qualitative_figure(images, {"1-Pred": pred, "GT": gt}, tmp_path / "q.png")
    (legend,) = saved[0].legends
    assert [t.get_text() for t in legend.get_texts()] == ["undefined", "wall", "chair"]
    colours = [tuple(h.get_facecolor()[:3]) for h in legend.legend_handles]
    assert colours[1] == pytest.approx(tuple(PALETTE[1] / 255))


def test_consistency_histograms_are_outlines(tmp_path, monkeypatch):
    from matplotlib.patches import Rectangle

    saved = saved_figures(monkeypatch)
    rng = np.random.default_rng(0)
    maps = {"1-Pred": rng.beta(3, 2, 500), "2-FT": rng.beta(4, 2, 500),
            "2-Pred": rng.beta(8, 1.5, 500)}
    plots.consistency_figure(maps, tmp_path / "c.png")
    (ax,) = saved[0].axes
    outlines = [p for p in ax.patches if not isinstance(p, Rectangle)]
    assert len(outlines) == 3 and not any(p.get_fill() for p in outlines)
    assert len({p.get_edgecolor() for p in outlines}) == 3  # one colour each
    assert not [p for p in ax.patches if isinstance(p, Rectangle)]  # no translucent bars


def test_the_headline_is_the_best_competing_network_with_a_scene_interval():
    """URMA's best epoch was chosen on the test frames and 1-Pred is Generalization's
    reference: neither heads the line; seeds are averaged within a scene first."""
    df = metrics_frame()
    urma, lwf = df["method"] == "URMA", df["method"] == "2-LwF"
    df.loc[urma & (df["stream"] == "test"), "accuracy"] = 0.9
    df.loc[lwf & (df["stream"] == "pretrain_test"), "accuracy"] -= 0.1
    table = tables.build_table(df, scenes=list(S), title="hand")
    assert headline.best(table, tables.ADAPTATION)[0] == "2-Pred"
    name, mean, lo, hi, n = headline.best(table, tables.ADAPTATION)  # 2-Pred's scenes 61, 48
    assert (mean, n) == (pytest.approx(54.5), 2)
    half = scipy.stats.t.ppf(0.975, 1) * np.std([61.0, 48.0], ddof=1) / np.sqrt(2)
    assert (lo, hi) == pytest.approx((54.5 - half, 54.5 + half))
    assert headline.headline(table) == (
        f"best non-oracle network on Adaptation accuracy 2-Pred 54.5% (95% CI {lo:.1f}–{hi:.1f} "
        "over 2 scenes); on Generalization accuracy 2-Pred 67.0% (95% CI 67.0–67.0 over 2 "
        "scenes)")


def write_run(root: Path, name: str, source: str = "synthetic") -> Path:
    folder = root / "results" / name
    folder.mkdir(parents=True)
    metrics_frame().to_csv(folder / "metrics.csv", index=False)
    cfg = {"name": name, "runs_dir": str(root / "runs"),
           "data": {"source": source, "scenes": list(S)}}  # fmt: skip
    (folder / "config.yaml").write_text(yaml.safe_dump(cfg))
    return folder


def test_cli_writes_every_output(tmp_path, capsys):
    folder = write_run(tmp_path, "hand", source="scannet")
    sequential_frame().to_csv(folder / "sequential.csv", index=False)
    data = tmp_path / "runs" / "hand" / "figures_data"
    data.mkdir(parents=True)
    rng = np.random.default_rng(1)
    # arrays named by what they are: <kind>:<strategy>:<round> (the report names them)
    np.savez(data / "qualitative_scene_a.npz", images=rng.integers(0, 255, (2, 16, 16, 3),
             dtype=np.uint8), **{"pred:pretrained:0": np.ones((2, 16, 16), np.uint8)})  # fmt: skip
    np.savez(data / "consistency_scene_a.npz", **{"conf:pretrained:0": rng.random(500),
             "conf:replay:1": rng.random(500)})  # fmt: skip
    assert main(["report", "--run", "hand", "--results-dir", str(tmp_path / "results")]) == 0
    printed = capsys.readouterr().out
    assert "| **61.0 ± 1.4** |" in printed
    for name in ["table.md", "table.tex", "table.csv", "stats.md", "stats.csv", "cost.md",
                 "findings.md", "findings.csv", "sequential.md", "paper.md",
                 "bars_accuracy.png", "bars_miou.png",
                 "sequential_accuracy.png", "qualitative_scene_a.png",
                 "consistency_scene_a.png"]:  # fmt: skip
        assert (folder / name).is_file(), name
    assert "Pseudo-labels on the adaptation frames" in (folder / "table.md").read_text()
    assert "61.0 ± 1.4 / 66.9 (-5.9)" in (folder / "paper.md").read_text()
    assert len(pd.read_csv(folder / "findings.csv")) == len(findings.CLAIMS)
    check_latex_structure((folder / "table.tex").read_text())


def test_timings_csv_joins_each_jobs_rows(tmp_path):
    """A run keeps each job's wall time and peak memory in timings.csv: its cost table is the
    one of a metrics.csv that carries them on every row."""
    folder = write_run(tmp_path, "split")
    df = metrics_frame()
    df["job"] = df[["strategy", "scene", "seed", "round"]].astype(str).agg("__".join, axis=1)
    df.drop(columns=["wall_s", "peak_rss_mb"]).to_csv(folder / "metrics.csv", index=False)
    per_job = df.groupby("job", as_index=False)[["wall_s", "peak_rss_mb"]].first()
    per_job.sample(frac=1.0, random_state=0).to_csv(folder / "timings.csv", index=False)
    joined = from_results(tmp_path / "results", "split").metrics
    pd.testing.assert_frame_equal(cost.cost_table(joined), cost.cost_table(df))
    (folder / "timings.csv").write_text("job,seconds\nx,1\n")
    with pytest.raises(UserError, match="timings.csv has no column 'wall_s'"):
        from_results(tmp_path / "results", "split")


def test_cli_errors_name_what_to_do(tmp_path, capsys):
    assert main(["report", "--run", "nope", "--results-dir", str(tmp_path)]) == 2
    assert "no " in capsys.readouterr().err
    assert main(["report"]) == 2
    assert "--run NAME" in capsys.readouterr().err
    assert main(["report", "--experiment", "x"]) == 2
    assert "--tracking-uri" in capsys.readouterr().err
    folder = write_run(tmp_path, "broken")
    (folder / "metrics.csv").write_text("seed,scene\n0,a\n")
    assert main(["report", "--run", "broken", "--results-dir", str(tmp_path / "results")]) == 2
    assert "missing column" in capsys.readouterr().err


def test_write_report_without_config(tmp_path):
    run = RunData(name="bare", metrics=metrics_frame(seeds=(0,)), source="memory")
    report = write_report(run, tmp_path)
    assert not (tmp_path / "paper.md").exists() and not (tmp_path / "sequential.md").exists()
    assert all(f.is_file() for f in report.files)


def test_report_from_mlflow(tmp_path, capsys, monkeypatch):
    from scenecl.benchmark.tracking.tracker import Tracker, client

    monkeypatch.chdir(tmp_path)  # a sqlite store keeps artifacts in ./mlruns

    folder = write_run(tmp_path, "tracked")
    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    tracker = Tracker(uri, "tracked", "exp")
    tracker.log_config(folder / "config.yaml")
    tracker.log_artifact(tracker.parent_id, folder / "metrics.csv")
    tracker.end()
    out = tmp_path / "from-mlflow"
    argv = ["report", "--tracking-uri", uri, "--experiment", "exp", "--out", str(out)]
    assert main(argv) == 0
    assert "| **61.0 ± 1.4** |" in (out / "table.md").read_text()
    logged = {a.path for a in client(uri).list_artifacts(tracker.parent_id, "report")}
    assert "report/table.tex" in logged and "report/bars_accuracy.png" in logged
    assert main(["report", "--tracking-uri", uri, "--experiment", "missing"]) == 2
    assert "no MLflow experiment 'missing'" in capsys.readouterr().err
    # the same report as from the results folder
    local = write_report(from_results(tmp_path / "results", "tracked"), tmp_path / "local")
    assert (local.out / "table.md").read_text() == (out / "table.md").read_text()


# -- findings ----------------------------------------------------------------------------------


def test_verdicts_follow_the_fixed_rules():
    by_kind = {c.kind: c for c in findings.CLAIMS}
    greater, same, above, level = (by_kind[k] for k in ("greater", "equivalent", "above",
                                                        "level"))
    assert findings.verdict(greater, 3.4, 0.1, 5.0) == "reproduced"
    assert findings.verdict(greater, 3.4, -0.1, 5.0) == "inconclusive"
    assert findings.verdict(greater, 3.4, -4.0, 0.0) == "not reproduced"
    assert findings.verdict(greater, 3.4, np.nan, np.nan) == "inconclusive"
    assert findings.verdict(same, 1.1, -1.9, 1.9) == "reproduced"
    assert findings.verdict(same, 1.1, -1.0, 2.5) == "inconclusive"
    assert findings.verdict(same, 1.1, 2.1, 6.0) == "not reproduced"
    assert findings.verdict(above, -2.5, -4.9, -1.0) == "reproduced"  # bound −5
    assert findings.verdict(above, -2.5, -10.0, -6.0) == "not reproduced"
    assert findings.verdict(level, 93.0, 89.0, 97.0) == "reproduced"
    assert findings.verdict(level, 93.0, 97.0, 99.0) == "inconclusive"
    assert findings.verdict(level, 93.0, 98.5, 99.5) == "not reproduced"


def test_findings_of_a_run_match_the_scene_level_comparisons(table, tmp_path):
    rows = {r.finding: r for r in findings.findings(table)}
    assert len(rows) >= 8 and {r.verdict for r in rows.values()} <= {
        "reproduced", "not reproduced", "inconclusive"}
    pse = rows["1-Pse > 1-Pred (Adaptation, accuracy)"]
    c = stats.compare(table, "1-Pse", "1-Pred", tables.ADAPTATION, "accuracy")
    # scene_a (55-50, 57-52) → 5, scene_b (41-40, 41-44) → -1
    assert pse.measured == pytest.approx(2.0) == pytest.approx(c.diff)
    assert (pse.lo, pse.hi, pse.n) == (pytest.approx(c.ci_low), pytest.approx(c.ci_high), 2)
    assert pse.paper == pytest.approx(54.9 - 51.5) and pse.verdict == "inconclusive"
    assert rows["a third round does not help: 2-Pred > 3-Pred (Adaptation, accuracy)"].n == 0
    gt = next(r for k, r in rows.items() if k.startswith("GT-Pse level"))
    assert gt.measured == pytest.approx(87.5) and gt.paper == pytest.approx(93.0)
    frame = findings.to_frame(list(rows.values()))
    assert list(frame.columns) == ["finding", "paper", "measured", "lo", "hi", "unit", "n",
                                   "verdict"]
    md = findings.to_markdown(list(rows.values()), table)
    assert "Unit: the scene" in md and "| 1-Pse > 1-Pred (Adaptation, accuracy) | +3.4 | +2.0 |" \
        in md
