"""``scenecl bench online``: the online loop's stages per frame, of each strategy and of the
baseline (predict alone), in the printed table and the JSON alike. No timing is asserted: only
that the figures are the stream's own and agree with one another."""

import json

import pytest
from in_process import scenecl

from scenecl.benchmark.bench.online import summarise, timed_pairs


@pytest.fixture(scope="module")
def bench(smoke_root, smoke_cache, tmp_path_factory):
    out = tmp_path_factory.mktemp("bench-online")
    done = scenecl(None, "bench", "online", "--config", "smoke", f"data.root={smoke_root}",
                   f"data.cache_dir={smoke_cache}", f"runs_dir={out / 'runs'}",
                   f"results_dir={out / 'results'}", "online.strategies=[tent,finetune]",
                   "--repeats", "1", "--json", out / "online.json")
    assert done.returncode == 0, done.stderr
    return done.stdout, json.loads((out / "online.json").read_text())


def _table(stdout: str) -> dict[str, list[float]]:
    lines = stdout.splitlines()
    start = next(i for i, line in enumerate(lines) if line.split()[:1] == ["strategy"]) + 1
    return {line.split()[0]: [float(v.rstrip("x")) for v in line.split()[1:]]
            for line in lines[start:] if line.startswith("  ")}


def test_the_table_has_the_baseline_and_every_strategy_with_consistent_figures(bench):
    stdout, result = bench
    table = _table(stdout)
    assert list(table) == ["frozen", "tent", "finetune"]  # the baseline first, added
    assert list(result["strategies"]) == list(table)
    for name, (predict, integrate, adapt, total, fps, ratio) in table.items():
        row = result["strategies"][name]
        assert [row[k] for k in ("predict_ms", "integrate_ms", "adapt_ms", "total_ms", "fps")] \
            == pytest.approx([predict, integrate, adapt, total, fps], abs=0.051)
        assert total == pytest.approx(predict + integrate + adapt, abs=0.011)
        assert fps == pytest.approx(1e3 / total, abs=0.051)
        assert ratio == pytest.approx(row["ratio"], abs=0.006)
    # one repeat: each strategy next to a baseline stream of its own, its ratio against that one
    runs = {name: row["runs"] for name, row in result["strategies"].items()}
    assert [len(r) for r in runs.values()] == [2, 1, 1]
    for name, baseline in (("tent", runs["frozen"][0]), ("finetune", runs["frozen"][1])):
        assert result["strategies"][name]["ratio"] == pytest.approx(
            runs[name][0]["total_ms"] / baseline["total_ms"], abs=0.001)


def test_the_stages_are_the_streams_own(bench):
    """Predict alone fuses nothing and adapts nothing; TENT adapts without a map; fine-tuning
    fuses its predictions in the map and trains on it."""
    rows = bench[1]["strategies"]
    assert rows["frozen"]["integrate_ms"] == rows["frozen"]["adapt_ms"] == 0.0
    assert rows["frozen"]["ratio"] == 1.0
    assert rows["tent"]["integrate_ms"] == 0.0 < rows["tent"]["adapt_ms"]
    assert rows["finetune"]["integrate_ms"] > 0.0 and rows["finetune"]["adapt_ms"] > 0.0
    assert bench[1]["frames"] == 22 and bench[1]["chunk"] == 4  # scene0000 of smoke, in 6 chunks


def _run(total: float) -> dict:
    return {"predict_ms": total, "integrate_ms": 0.0, "adapt_ms": 0.0, "total_ms": total,
            "fps": round(1e3 / total, 1)}


def test_a_strategy_shows_its_best_run_and_its_ratio_paired_within_repeats():
    """A machine that is slow after the first repeat: the best run is shown, and the ratio pairs
    each repeat with its own baseline (12/4, 20/10, 20/10: median 2, not the bests' 3)."""
    out = summarise({"frozen": [_run(4.0), _run(10.0), _run(10.0)],
                     "tent": [_run(12.0), _run(20.0), _run(20.0)]},
                    {"frozen": [], "tent": [3.0, 2.0, 2.0]})
    assert out["tent"]["total_ms"] == 12.0 and out["tent"]["ratio"] == 2.0
    assert out["tent"]["ratios"] == [3.0, 2.0, 2.0] and len(out["tent"]["runs"]) == 3
    assert out["frozen"]["total_ms"] == 4.0 and out["frozen"]["ratio"] == 1.0


def test_each_strategy_runs_next_to_the_baseline_in_alternating_order():
    calls = []

    class Streams:  # the OnlineStreams interface, recording the order of the streams
        def cost(self, name):
            calls.append(name)
            return {"predict_ms": 2.0, "integrate_ms": 1.0 if name == "finetune" else 0.0,
                    "adapt_ms": 0.0 if name == "frozen" else 5.0}

    names = ["frozen", "tent", "finetune"]
    runs, ratios = {n: [] for n in names}, {n: [] for n in names}
    for repeat in range(2):
        timed_pairs(Streams(), repeat, names, runs, ratios)
    assert calls == ["frozen", "tent", "frozen", "finetune",
                     "tent", "frozen", "finetune", "frozen"]
    assert ratios == {"frozen": [], "tent": [3.5, 3.5], "finetune": [4.0, 4.0]}
    assert runs["finetune"][0] == {"predict_ms": 2.0, "integrate_ms": 1.0, "adapt_ms": 5.0,
                                   "total_ms": 8.0, "fps": 125.0}
    runs, ratios = {"frozen": []}, {"frozen": []}
    timed_pairs(Streams(), 0, ["frozen"], runs, ratios)  # the baseline is the only strategy
    assert len(runs["frozen"]) == 1 and ratios == {"frozen": [1.0]} and calls[-1] == "frozen"
