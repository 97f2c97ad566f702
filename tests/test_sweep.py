"""The shift sweep: settings become configs, the pool is shared, the report's gains are paired
by scene (seeds averaged first) and compared with the default's."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from scenecl.benchmark.cli.sweep import chosen_settings
from scenecl.benchmark.config import ShiftConfig
from scenecl.benchmark.data.synthetic import generate
from scenecl.benchmark.data.synthetic.camera import trajectory
from scenecl.benchmark.data.synthetic.rooms import build_room
from scenecl.benchmark.data.synthetic.shift import (
    CLUTTER_ITEMS,
    DEFAULT_LEVEL,
    FACTORS,
    FULL,
    PATH_FACTORS,
    Shift,
)
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.runs.sweep import (
    GAINS,
    GAP,
    GROUPS,
    SETTINGS,
    differences,
    link_pool,
    pairing,
    setting_config,
    share_pool,
    summarise,
    to_markdown,
    write_sweep_report,
)

ADAPT, TEST, ROUNDS, GEN = (g[0] for g in GAINS)


def test_ten_settings_three_groups_at_four_strengths_the_default_shared():
    assert len(SETTINGS) == 10 and list(SETTINGS)[0] == "default"
    assert {s for s, (g, _) in SETTINGS.items() if g == "viewpoint"} == {
        "viewpoint-0.25", "viewpoint-0.75", "viewpoint-1.0"}
    assert sorted(f for fs in GROUPS.values() for f in fs) == sorted(FACTORS)
    # the frozen default is DEFAULT_LEVEL of every factor's full strength
    assert ShiftConfig().model_dump() == {f: DEFAULT_LEVEL * FULL[f] for f in FACTORS}


def test_a_setting_is_its_group_at_its_level_the_others_at_the_default():
    cfg = setting_config("smoke", [], "consistent-0.25", [0, 1, 2])
    assert cfg.name == "shift-consistent-0.25" and cfg.seeds == [0, 1, 2]
    assert cfg.adapt.strategies == ["finetune", "replay"] and cfg.adapt.rounds_of("replay") == 1
    assert cfg.synthetic.shift.model_dump() == pytest.approx({
        "materials": 0.075, "illumination": 0.25, "clutter": 0.25,  # 0.25 × full
        "view_dependent": 0.5, "sensor": 0.5, "viewpoint": 0.5})  # the default's
    assert cfg.data.root == ".cache/smoke-data-shift-consistent-0.25"
    assert cfg.results_dir.endswith("smoke-shift-sweep")
    assert setting_config("smoke", [], "appearance-1.0", [0]).synthetic.shift.sensor == 1.0
    assert setting_config("synthetic", [], "viewpoint-1.0", [0]).adapt.rounds_of("replay") == 1
    # the default is the base config's own shift and data (and so its pre-trained networks)
    default = setting_config("smoke", [], "default", [0])
    assert default.data.root == ".cache/smoke-data" and default.name == "shift-default"
    assert default.synthetic.shift == ShiftConfig()
    # the control: the default's shift with no revisit, in a data root of its own
    control = setting_config("smoke", [], "revisit-0", [0])
    assert control.synthetic.shift == ShiftConfig() and control.synthetic.revisit == 0.0
    assert default.synthetic.revisit > 0
    assert control.data.root == ".cache/smoke-data-shift-revisit-0"


def test_groups_pick_the_default_and_their_settings():
    assert chosen_settings(None, ["appearance"]) == [
        "default", "appearance-0.25", "appearance-0.75", "appearance-1.0"]
    assert chosen_settings(["viewpoint-1.0", "default"], None) == ["default", "viewpoint-1.0"]
    assert chosen_settings(None, None) == [*SETTINGS, "revisit-0"]  # the control last
    assert chosen_settings(["revisit-0"], None) == ["revisit-0"]
    with pytest.raises(UserError, match="--groups: unknown view; known: consistent"):
        chosen_settings(None, ["view"])
    with pytest.raises(UserError, match="--settings: unknown materials"):
        chosen_settings(["materials"], None)


def _poses(shift: Shift, revisit: float = 0.3) -> np.ndarray:
    """A sequence's camera path as the generator draws it (room, clutter, trajectory)."""
    job = generate.SequenceJob("scene0000_00", "adaptation", 0, shift, revisit, 40, (48, 64), 1,
                               0.0, 0.0, 8.0)
    room = build_room(job.rng(generate._LAYOUT, per_sequence=False),
                      clutter=int(round(shift.clutter * CLUTTER_ITEMS)),
                      clutter_rng=job.rng(generate._CLUTTER, per_sequence=False))
    return trajectory(room, job.frames, job.rng(generate._TRAJECTORY), shift.viewpoint,
                      job.revisit)


def test_only_the_path_factors_move_the_camera_so_only_appearance_pairs_frame_by_frame():
    default = Shift(**ShiftConfig().model_dump())
    for factor in PATH_FACTORS:
        moved = _poses(Shift(**(ShiftConfig().model_dump() | {factor: 1.0})))
        assert not np.allclose(moved, _poses(default)), factor
    # no revisit: every frame walks outwards, along a longer path (the control pairs scene by
    # scene)
    control = _poses(default, revisit=0.0)
    assert control.shape == _poses(default).shape and not np.allclose(control, _poses(default))
    assert pairing("appearance") == "frame by frame"
    assert pairing("consistent") == pairing("viewpoint") == "scene by scene"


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


def _metrics(rounds_gain: dict[tuple[int, int], float]) -> pd.DataFrame:
    """Per (scene i, seed s) in ``rounds_gain``: 1-Pred test 0.50 + 0.01 i + 0.02 s, source
    accuracy 0.60 + 0.04 s (gap 10 − i + 2 s points), 1-Pse + 3 (test) and + 5 (adaptation
    frames) points, 2-Pred = 1-Pred + the given gain on the test frames and 2-Pred − 2-FT = 2
    on generalization. A (scene, seed) without a gain has no round-1 jobs."""
    rows = []
    for i, s in sorted(rounds_gain):
        scene = f"scene{i:04d}"
        pred = 0.50 + 0.01 * i + 0.02 * s
        common = dict(seed=s, scene=scene, selection="last", eval_scene=scene, miou=0.2)
        ref = dict(common, strategy="pretrained", round=0)
        rows += [
            dict(ref, kind="pred", stream="test", accuracy=pred),
            dict(ref, kind="pred", stream="pretrain_test", eval_scene="pretrain",
                 accuracy=0.60 + 0.04 * s),
            dict(ref, kind="pse", stream="test", accuracy=pred + 0.03, mapped_share=0.9),
            dict(ref, kind="pred", stream="adapt", accuracy=0.5),
            dict(ref, kind="pse", stream="adapt", accuracy=0.55, corrected=0.3, broken=0.05),
        ]
        if (gain := rounds_gain[(i, s)]) is not None:
            rows += [
                dict(common, strategy="replay", round=1, kind="pred", stream="test",
                     accuracy=pred + gain / 100),
                dict(common, strategy="replay", round=1, kind="pred", stream="pretrain_test",
                     eval_scene="pretrain", accuracy=0.60),
                dict(common, strategy="finetune", round=1, kind="pred", stream="pretrain_test",
                     eval_scene="pretrain", accuracy=0.58),
            ]
    return pd.DataFrame(rows)


# 2-Pred − 1-Pred (points) per (scene, seed). The default's scene means: 3, 2, 6 and 20 (scene
# 3, which the other setting lacks); the other's: 5, 2 and 10 (scene 2: seed 0 only, its seed 1
# has no 2-Pred; pooling rows would give (4 + 6 + 2 + 2 + 10) / 5 = 4.8, not 17/3).
DEFAULT_GAINS = {(0, 0): 2, (0, 1): 4, (1, 0): 1, (1, 1): 3, (2, 0): 5, (2, 1): 7,
                 (3, 0): 20, (3, 1): 20}
OTHER_GAINS = {(0, 0): 4, (0, 1): 6, (1, 0): 2, (1, 1): 2, (2, 0): 10, (2, 1): None}
T_975_2 = 4.302652729749462  # t quantile, 2 degrees of freedom (3 scenes)


def test_summary_averages_seeds_within_a_scene_then_takes_the_scene_as_the_unit():
    s = summarise({"default": _metrics(DEFAULT_GAINS),
                   "appearance-1.0": _metrics(OTHER_GAINS)}).set_index("setting")
    other = s.loc["appearance-1.0"]
    assert (other["group"], other["level"], other["seeds"]) == ("appearance", 1.0, 2)
    assert other[ROUNDS] == pytest.approx(17 / 3) and other[f"{ROUNDS} n"] == 3
    # scene means 5, 2, 10: sd = sqrt(((5 − 17/3)² + (2 − 17/3)² + (10 − 17/3)²) / 2)
    half = T_975_2 * np.sqrt((4 / 9 + 121 / 9 + 169 / 9) / 2) / np.sqrt(3)
    assert other[f"{ROUNDS} CI low"] == pytest.approx(17 / 3 - half)
    assert s.loc["default", ROUNDS] == pytest.approx(31 / 4)
    # gap per (scene, seed) 10 − i + 2 s: seeds averaged, 11 − i over scenes 0–2 (and 8)
    assert other[GAP] == pytest.approx(10.0) and s.loc["default", GAP] == pytest.approx(9.5)
    assert other[f"{GAP} CI high"] == pytest.approx(10 + T_975_2 / np.sqrt(3))
    assert other[TEST] == pytest.approx(3.0) and other[ADAPT] == pytest.approx(5.0)
    assert other[GEN] == pytest.approx(2.0) and other["corrected"] == pytest.approx(30.0)


def test_differences_to_the_default_are_paired_by_scene():
    d = differences({"default": _metrics(DEFAULT_GAINS),
                     "appearance-1.0": _metrics(OTHER_GAINS)}).set_index("gain")
    assert list(d.index) == [g[0] for g in GAINS] and set(d["setting"]) == {"appearance-1.0"}
    r = d.loc[ROUNDS]
    # scenes 0–2 only (the other lacks scene 3): 5 − 3, 2 − 2, 10 − 6 = 2, 0, 4; an unpaired
    # difference of the means would be 17/3 − 31/4
    assert r["difference n"] == 3 and r["difference"] == pytest.approx(2.0)
    half = T_975_2 * 2.0 / np.sqrt(3)  # sd of (2, 0, 4) is 2
    assert (r["difference CI low"], r["difference CI high"]) == pytest.approx((2 - half,
                                                                               2 + half))
    # sign flips of (2, 0, 4): |Σ| ≥ 6 in 4 of the 8 patterns; Holm over the 4 rows: 4 × 0.5
    assert r["p"] == pytest.approx(0.5) and r["p_holm"] == pytest.approx(1.0)
    assert d.loc[TEST, "difference"] == pytest.approx(0.0) and d.loc[TEST, "p"] == 1.0
    assert differences({"appearance-1.0": _metrics(OTHER_GAINS)}).empty


def test_report_states_unit_n_and_pairing_and_writes_the_figures(tmp_path):
    runs = {}
    for name, gains in (("default", DEFAULT_GAINS), ("appearance-1.0", OTHER_GAINS),
                        ("viewpoint-0.25", OTHER_GAINS), ("revisit-0", OTHER_GAINS)):
        (tmp_path / name).mkdir()
        _metrics(gains).to_csv(tmp_path / name / "metrics.csv", index=False)
        runs[name] = tmp_path / name
    files = write_sweep_report(tmp_path / "sweep", runs)
    assert all(f.is_file() and f.stat().st_size > 0 for f in files)
    md = (tmp_path / "sweep" / "sweep.md").read_text()
    assert "unit: scene, n = 3/4 scenes (seeds averaged within a scene" in md
    assert "unit: scene, n = 3 scenes (seeds averaged within a scene)" in md
    assert "paired with the default frame by frame: appearance" in md
    assert "scene by scene: consistent, viewpoint, revisit-0" in md
    assert "| revisit-0 | control: revisit | 0.0 |" in md
    assert "| appearance-1.0 | 2-Pred − 1-Pred, test frames | +2.00 [" in md
    diffs = pd.read_csv(tmp_path / "sweep" / "sweep_differences.csv")
    assert len(diffs) == 3 * len(GAINS) and diffs["p_holm"].ge(diffs["p"]).all()
    summary = pd.read_csv(tmp_path / "sweep" / "sweep.csv")
    assert np.isfinite(summary[GAP]).all()
    assert "not run" in to_markdown(summary, pd.DataFrame())
