"""The report of an online run: one row per strategy with scene-level intervals, the accuracy
curves over the frames seen, the findings' verdicts and the run's headline, on a hand-made
metrics table whose numbers can be checked by hand, and on a real smoke online run."""

import numpy as np
import pandas as pd
import pytest
import scipy.stats
import yaml

from scenecl.benchmark.cli import main
from scenecl.benchmark.report import headline, online, plots
from scenecl.benchmark.report.findings import INCONCLUSIVE, NOT_REPRODUCED, REPRODUCED
from scenecl.benchmark.report.names import online_name
from scenecl.benchmark.report.sources import from_results
from scenecl.benchmark.report.tables import AVG, check_metrics
from scenecl.benchmark.report.writer import write_report

S = ("scene_a", "scene_b", "scene_c")
SEEDS = (0, 1)
SEED_STEP = 0.02  # seed 1 scores this much above seed 0: a scene's seed mean is +0.01
# seed 0's prequential accuracy per scene; test = it + 0.05
PREQ = {
    "frozen": (0.40, 0.30, 0.50),
    "tent": (0.41, 0.32, 0.50),
    "cotta": (0.42, 0.31, 0.52),
    "finetune": (0.45, 0.36, 0.55),
    "replay": (0.48, 0.37, 0.58),
}
GEN = {"frozen": 0.60, "tent": 0.58, "cotta": 0.59, "finetune": 0.50, "replay": 0.57}
STEPS_PER_JOB = {"frozen": 0, "tent": 3, "cotta": 3, "finetune": 6, "replay": 6}
FRAMES = {"scene_a": 12, "scene_b": 12, "scene_c": 10}  # the streams' lengths, chunks of 4


def steps_of(scene: str) -> list[int]:
    n = FRAMES[scene]
    return [*range(4, n, 4), n]


def online_frame(preq=PREQ, oracle: float | None = None) -> pd.DataFrame:
    """metrics.csv rows (with timings.csv's columns) of an online run; ``oracle``: also a
    supervised (ground truth) strategy with this prequential accuracy everywhere."""
    rows = []

    def add(strategy, rnd, kind, stream, scene, seed, acc, step=0, pixels=1000, **cost):
        rows.append({
            "run": "hand", "protocol": "online", "job": f"{strategy}__{scene}__r1__s{seed}"
            if rnd else f"pretrained__{scene}__r0__s{seed}", "seed": seed, "strategy": strategy,
            "scene": scene, "round": rnd, "kind": kind, "selection": "last", "step": step,
            "stream": stream, "eval_scene": "pretrain" if stream == "pretrain_test" else scene,
            "accuracy": acc, "miou": acc / 2, "pixels": pixels,
            "train_frames": FRAMES[scene], "test_frames": 3, **cost,
        })  # fmt: skip

    strategies = dict(preq) | ({"supervised": (oracle,) * len(S)} if oracle else {})
    for seed in SEEDS:
        for k, scene in enumerate(S):
            ref = {"wall_s": 1.0, "peak_rss_mb": 500.0}
            for stream, acc in (("test", PREQ["frozen"][k] + 0.05), ("pretrain_test", 0.60),
                                ("adapt", PREQ["frozen"][k])):
                add("pretrained", 0, "pred", stream, scene, seed, acc, **ref)
            add("pretrained", 0, "pse", "test", scene, seed, 0.47, **ref)
            add("ground_truth", 0, "pse", "test", scene, seed, 0.90, **ref)
            for strategy, accs in strategies.items():
                acc = accs[k] + SEED_STEP * seed
                cost = {"grad_steps": STEPS_PER_JOB.get(strategy, 6), "wall_s": 2.0,
                        "peak_rss_mb": 600.0 + 10 * seed, "predict_ms": 3.0 + seed,
                        "integrate_ms": 2.0 if strategy in ("finetune", "replay") else 0.0,
                        "adapt_ms": 10.0 * STEPS_PER_JOB.get(strategy, 6)}
                add(strategy, 1, "pred", "prequential", scene, seed, acc, **cost)
                add(strategy, 1, "pred", "test", scene, seed, acc + 0.05, **cost)
                add(strategy, 1, "pred", "pretrain_test", scene, seed,
                    GEN.get(strategy, 0.6) + 0.01 * k, **cost)
                for step in steps_of(scene):
                    empty = strategy == "tent" and scene == "scene_b" and step == 8
                    add(strategy, 1, "pred", "online", scene, seed,
                        0.0 if empty else acc + 0.01 * step, step=step,
                        pixels=0 if empty else 1000, **cost)
    return pd.DataFrame(rows)


def seed_means(strategy: str, preq=PREQ) -> np.ndarray:
    """Per scene, the mean over its seeds of the prequential accuracy (%)."""
    return 100 * (np.array(preq[strategy]) + SEED_STEP / 2)


def t_half(per_scene: np.ndarray) -> float:
    n = per_scene.size
    return scipy.stats.t.ppf(0.975, n - 1) * per_scene.std(ddof=1) / np.sqrt(n)


@pytest.fixture(scope="module")
def table():
    return online.build(online_frame(), scenes=list(S), title="hand")


def test_one_row_per_strategy_with_the_mean_over_scenes_and_its_t_interval(table):
    assert table.rows == ["Frozen", "TENT", "CoTTA", "FT", "Replay", "1-Pred", "1-Pse", "GT-Pse"]
    per_scene = seed_means("replay")
    mean, half, mark = table.scores.cell("accuracy", online.PREQUENTIAL, "Replay", AVG)
    assert (mean, half) == pytest.approx((per_scene.mean(), t_half(per_scene)))
    assert mark == "bold"  # the best strategy
    # Gen.: Frozen never changed (it is 1-Pred): the best of those that adapt is bold
    assert table.scores.cell("accuracy", online.GENERALIZATION, "Frozen", AVG)[2] == ""
    assert table.scores.cell("accuracy", online.GENERALIZATION, "CoTTA", AVG)[2] == "bold"
    # steps per adaptation frame, per scene, then over scenes
    steps = np.array([6 / 12, 6 / 12, 6 / 10])
    mean, half, _ = table.compute.cell("steps_per_frame", online.COMPUTE, "FT", AVG)
    assert (mean, half) == pytest.approx((steps.mean(), t_half(steps)))
    assert table.compute.cell("peak_rss_mb", online.COMPUTE, "FT", AVG)[0] == pytest.approx(605)

    md = online.to_markdown(table)
    assert f"| Replay | **{per_scene.mean():.1f} ± {t_half(per_scene):.1f}** |" in md
    assert "unit: scene, n = 3; seeds 0,1 averaged within a scene" in md
    assert "| FT | 3.5 ± 0.0 | 2.0 ± 0.0 | 60.0 ± 0.0 | 0.53 ± 0.14 | 605 ± 0 |" in md
    assert "2-Pred" not in md and "2-FT" not in md  # the offline table's rounds
    csv = online.to_csv(table).set_index(["strategy", "scene"])
    assert csv.loc[("Replay", AVG), "Prequential:accuracy"] == round(per_scene.mean(), 4)
    assert csv.loc[("Replay", AVG), "Prequential:accuracy:ci95"] == round(t_half(per_scene), 4)
    assert csv.loc[("Replay", "scene_c"), "Prequential:accuracy"] == round(per_scene[2], 4)
    tex = online.to_latex(table)
    assert tex.count(r"\textbf") == 6  # the best strategy of each score column, no cost column
    body = [line for line in tex.splitlines() if line.split(" & ")[0] in table.rows]
    assert len(body) == len(table.rows) and all(line.count("&") == 11 for line in body)


def test_the_curves_average_seeds_then_scenes_on_the_steps_every_scene_has(tmp_path):
    df = check_metrics(online_frame(), name=online_name)
    curves = online.stream_curves(df, ["Frozen", "TENT", "Replay"])
    replay = curves.lines["Replay"]
    assert replay["x"].tolist() == [4, 8]  # scene_c's stream ends at 10: no step 12
    at4 = seed_means("replay") + 100 * 0.01 * 4
    assert replay["mean"].iloc[0] == pytest.approx(at4.mean())
    assert (replay["lo"].iloc[0], replay["hi"].iloc[0]) == pytest.approx(
        (at4.mean() - t_half(at4), at4.mean() + t_half(at4)))
    # a chunk without labelled pixels has no score: not a 0 in the mean, and no step 8 for TENT
    assert curves.lines["TENT"]["x"].tolist() == [4]
    assert list(curves.lines) == ["Frozen", "TENT", "Replay"]
    assert "up to 8 (the longest stream has 12 frames)" in curves.caption()  # scene_c: 10
    path = plots.curves(curves.lines, tmp_path / "c.png", "frames seen", "accuracy (%)",
                        caption=curves.caption())
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def verdicts(preq) -> dict[str, str]:
    t = online.build(online_frame(preq), scenes=list(S))
    return {f.finding: f.verdict for f in online.findings(t)}


def test_the_findings_verdicts_follow_the_data():
    key = "Replay beats TENT in prequential accuracy"
    tested = {f.finding: f for f in online.findings(online.build(online_frame()))}
    d = seed_means("replay") - seed_means("tent")
    assert (tested[key].measured, tested[key].n) == (pytest.approx(d.mean()), 3)
    assert (tested[key].lo, tested[key].hi) == pytest.approx((d.mean() - t_half(d),
                                                              d.mean() + t_half(d)))
    assert tested[key].verdict == REPRODUCED
    assert tested["FT beats Frozen in prequential accuracy"].verdict == REPRODUCED
    assert "Replay beats FT in Gen. accuracy (forgets less)" in tested
    assert not any("2-Pred" in k for k in tested)

    flipped = PREQ | {"replay": PREQ["tent"], "tent": PREQ["replay"]}
    assert verdicts(flipped)[key] == NOT_REPRODUCED
    noisy = PREQ | {"replay": tuple(np.add(PREQ["tent"], (0.05, -0.05, 0.01)))}
    assert verdicts(noisy)[key] == INCONCLUSIVE
    missing = {k: v for k, v in PREQ.items() if k != "tent"}
    t = online.build(online_frame(missing))
    gone = {f.finding: f for f in online.findings(t)}[key]
    assert (gone.n, gone.verdict) == (0, INCONCLUSIVE)


def test_the_headline_is_the_best_non_oracle_strategys_prequential_accuracy():
    t = online.build(online_frame(oracle=0.85), scenes=list(S))
    assert "GT-FT (oracle)" in t.rows  # trained on ground truth: it does not head the line
    per_scene = seed_means("replay")
    lo, hi = per_scene.mean() - t_half(per_scene), per_scene.mean() + t_half(per_scene)
    assert headline.headline(t.scores) == (
        f"best non-oracle strategy on prequential accuracy Replay {per_scene.mean():.1f}% "
        f"(95% CI {lo:.1f}–{hi:.1f} over 3 scenes)")


def test_scenecl_report_of_an_online_run_writes_its_own_outputs(tmp_path, capsys):
    folder = tmp_path / "results" / "hand"
    folder.mkdir(parents=True)
    online_frame().to_csv(folder / "metrics.csv", index=False)
    # a ScanNet run would have paper.md offline; the protocol is in metrics.csv's rows
    (folder / "config.yaml").write_text(yaml.safe_dump(
        {"name": "hand", "runs_dir": str(tmp_path / "runs"), "data": {"source": "scannet"}}))
    assert main(["report", "--run", "hand", "--results-dir", str(tmp_path / "results")]) == 0
    assert "## Run hand, online protocol" in capsys.readouterr().out
    for name in ["table.md", "table.tex", "table.csv", "online_accuracy.png", "findings.md",
                 "findings.csv", "stats.md", "stats.csv", "cost.md"]:
        assert (folder / name).is_file(), name
    for name in ["bars_accuracy.png", "paper.md"]:  # the paper's, offline
        assert not (folder / name).exists(), name
    assert "| Replay |" in (folder / "cost.md").read_text()
    assert "2-Pred" not in (folder / "cost.md").read_text()
    found = pd.read_csv(folder / "findings.csv")
    assert len(found) == len(online.CLAIMS) and found["paper"].isna().all()
    assert "| Replay − TENT | Prequential | accuracy | 3 |" in (folder / "stats.md").read_text()


def test_report_of_a_real_smoke_online_run(smoke_online, tmp_path):
    cfg, metrics = smoke_online
    report = write_report(from_results(cfg.results_dir, "smoke"), tmp_path)
    text = (tmp_path / "table.md").read_text()
    for strategy in ("Frozen", "TENT", "CoTTA", "FT", "Replay"):
        assert f"| {strategy} | " in text, strategy
    assert "unit: scene, n = 2; seed 0" in text
    assert (tmp_path / "online_accuracy.png").is_file()
    assert set(pd.read_csv(tmp_path / "findings.csv")["verdict"]) <= {
        REPRODUCED, NOT_REPRODUCED, INCONCLUSIVE}
    assert headline.headline(report.table).startswith(
        "best non-oracle strategy on prequential accuracy ")
