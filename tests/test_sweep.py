"""The shift sweep: settings become configs, the pool is shared, the report's gains are paired."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from scenecl.benchmark.runs.sweep import (
    FACTORS,
    GAINS,
    SETTINGS,
    link_pool,
    setting_config,
    share_pool,
    summarise,
    write_sweep_report,
)


def test_a_setting_is_the_base_config_with_its_factors_run_name_and_data_root():
    cfg = setting_config("smoke", [], "view", [0, 1, 2])
    assert cfg.name == "shift-view" and cfg.seeds == [0, 1, 2]
    assert cfg.adapt.strategies == ["finetune", "replay"] and cfg.adapt.rounds_of("replay") == 1
    shift = cfg.synthetic.shift.model_dump()
    assert shift == {k: SETTINGS["view"].get(k, 0.0) for k in FACTORS}
    assert cfg.data.root.endswith("-shift-view") and cfg.results_dir.endswith("smoke-shift-sweep")
    assert setting_config("synthetic", [], "view", [0]).adapt.rounds_of("replay") == 1
    default = setting_config("smoke", [], "default", [0])
    base = setting_config("smoke", [], "default", [0]).synthetic.shift
    assert default.data.root == ".cache/smoke-data" and base == default.synthetic.shift


def test_the_pool_is_linked_not_rendered_again(tmp_path):
    src, dst = tmp_path / "a", tmp_path / "b"
    for name in ("scene0000_00", "scene0010_00", "scene0011_00"):
        (src / "scans" / name).mkdir(parents=True)
        (src / "scans" / name / "synthetic.json").write_text(name)
    (dst / "scans").mkdir(parents=True)
    link_pool(src, dst)
    assert sorted(p.name for p in (dst / "scans").iterdir()) == ["scene0010_00", "scene0011_00"]
    assert (dst / "scans" / "scene0010_00" / "synthetic.json").stat().st_ino == (
        src / "scans" / "scene0010_00" / "synthetic.json").stat().st_ino


def test_each_setting_links_the_pool_an_earlier_one_rendered(tmp_path):
    # a fresh sweep: no base data set yet; the first setting renders the pool into its root,
    # and the default's base data set (run last) links it instead of rendering it again
    base, first = tmp_path / "base", tmp_path / "first"
    (first / "scans" / "scene0010_00").mkdir(parents=True)
    (first / "scans" / "scene0010_00" / "synthetic.json").write_text("pool room")
    share_pool([base], first)  # nothing to share yet
    assert not base.exists()
    share_pool([base, first], base)
    assert (base / "scans" / "scene0010_00" / "synthetic.json").read_text() == "pool room"
    share_pool([base, first], first)  # linking what is there already is a no-op
    assert [p.name for p in (first / "scans").iterdir()] == ["scene0010_00"]


def _metrics(gain: float, seeds=(0, 1, 2)) -> pd.DataFrame:
    """Five scenes: 1-Pred, 1-Pse (seed-free), 2-FT and 2-Pred per seed, with 1-Pse − 1-Pred =
    ``gain`` points on every scene."""
    rows = []
    for i in range(5):
        scene = f"scene{i:04d}"
        base = 0.5 + 0.02 * i
        for seed in seeds:
            common = dict(seed=seed, scene=scene, selection="last", eval_scene=scene)
            rows += [
                dict(common, strategy="pretrained", round=0, kind="pred", stream="test",
                     accuracy=base, miou=0.2),
                dict(common, strategy="pretrained", round=0, kind="pse", stream="test",
                     accuracy=base + gain / 100, miou=0.2),
                dict(common, strategy="pretrained", round=0, kind="pred", stream="adapt",
                     accuracy=base, miou=0.2),
                dict(common, strategy="pretrained", round=0, kind="pse", stream="adapt",
                     accuracy=base + 2 * gain / 100, miou=0.2, corrected=0.3, broken=0.05),
                dict(common, strategy="replay", round=1, kind="pred", stream="test",
                     accuracy=base + 0.01 * (seed + 1), miou=0.2),
                dict(common, strategy="finetune", round=1, kind="pred", stream="pretrain_test",
                     eval_scene="pretrain", accuracy=0.6, miou=0.2),
                dict(common, strategy="replay", round=1, kind="pred", stream="pretrain_test",
                     eval_scene="pretrain", accuracy=0.62, miou=0.2),
            ]
    return pd.DataFrame(rows)


def test_summary_takes_the_scene_as_the_unit():
    s = summarise({"a": _metrics(4.0), "b": _metrics(-1.0)}).set_index("setting")
    adapt, test, rounds, gen = (g[0] for g in GAINS)
    assert s.loc["a", test] == pytest.approx(4.0) and s.loc["b", test] == pytest.approx(-1.0)
    assert s.loc["a", adapt] == pytest.approx(8.0)
    assert s.loc["a", f"{test} n"] == 5  # one unit per scene, not 15 scene × seed units
    assert s.loc["a", f"{rounds} n"] == 5 and s.loc["a", rounds] == pytest.approx(2.0)
    assert s.loc["a", gen] == pytest.approx(2.0)
    assert s.loc["a", f"{test} CI low"] > 0 and s.loc["b", f"{test} CI high"] < 0
    assert s.loc["a", "corrected"] == pytest.approx(30.0)


def test_report_writes_tables_and_figure(tmp_path):
    runs = {}
    for name, gain in (("materials", 0.5), ("view", 5.0)):
        (tmp_path / name).mkdir()
        _metrics(gain).to_csv(tmp_path / name / "metrics.csv", index=False)
        runs[name] = tmp_path / name
    files = write_sweep_report(tmp_path / "sweep", runs)
    md = (tmp_path / "sweep" / "sweep.md").read_text()
    assert "| view" in md and "+5.00" in md
    assert all(f.is_file() and f.stat().st_size > 0 for f in files)
    csv = pd.read_csv(tmp_path / "sweep" / "sweep.csv")
    assert np.isfinite(csv[GAINS[1][0]]).all()
