"""The calibration of the shift strength: properties of the data only, and the fixed rule."""

import pandas as pd
import pytest

from scenecl.benchmark.errors import UserError
from scenecl.benchmark.report.tables import check_metrics
from scenecl.benchmark.runs import calibration

SCENES = ("scene0000", "scene0001")


def reference_rows(source: float, target: tuple[float, float], gt_pse: float = 0.9,
                   mapped: float = 0.8, on_mapped: float = 0.95) -> pd.DataFrame:
    rows = []
    for scene, acc in zip(SCENES, target, strict=True):
        common = {"run": "c", "protocol": "independent", "seed": 0, "scene": scene, "step": 0,
                  "selection": "last", "miou": 0.2}
        rows += [
            dict(common, strategy="pretrained", round=0, kind="pred", stream="pretrain_test",
                 eval_scene="pretrain", accuracy=source),
            dict(common, strategy="pretrained", round=0, kind="pred", stream="test",
                 eval_scene=scene, accuracy=acc),
            dict(common, strategy="pretrained", round=0, kind="pse", stream="test",
                 eval_scene=scene, accuracy=acc + 0.03, mapped_share=mapped),
            dict(common, strategy="ground_truth", round=0, kind="pse", stream="test",
                 eval_scene=scene, accuracy=gt_pse, mapped_share=mapped,
                 mapped_accuracy=on_mapped),
        ]  # fmt: skip
    return pd.DataFrame(rows)


def test_properties_are_means_over_scenes():
    p = calibration.properties(check_metrics(reference_rows(0.65, (0.50, 0.60))))
    assert p["source accuracy"] == pytest.approx(65.0)
    assert p["1-Pred test"] == pytest.approx(55.0) and p["domain gap"] == pytest.approx(10.0)
    assert p["GT-Pse"] == pytest.approx(90.0) and p["GT-Pse coverage"] == pytest.approx(80.0)
    assert p["GT-Pse on mapped"] == pytest.approx(95.0) and p["scenes"] == 2


def test_the_rule_takes_the_gap_nearest_scannets_and_ties_to_the_weaker_shift():
    summary = calibration.summarise({
        0.35: reference_rows(0.65, (0.60, 0.62)),  # gap 4
        0.5: reference_rows(0.65, (0.55, 0.57)),  # gap 9: nearest 9.2
        0.65: reference_rows(0.65, (0.50, 0.52)),  # gap 14
    })  # fmt: skip
    assert calibration.choose(summary) == 0.5
    tie = calibration.summarise({0.5: reference_rows(0.65, (0.551, 0.561)),  # gap 9.4
                                 0.8: reference_rows(0.65, (0.555, 0.557))})  # gap 9.4
    assert calibration.choose(tie) == 0.5
    implausible = calibration.summarise({0.5: reference_rows(0.30, (0.20, 0.22))})
    with pytest.raises(UserError, match="source accuracy"):
        calibration.choose(implausible)
    md = calibration.to_markdown(summary, 0.5)
    assert "**0.50**" in md and "ScanNet (paper)" in md and "unit: scene" in md


def test_candidates_scale_every_factor_and_never_adapt():
    cfg = calibration.candidate_config("smoke", [], 0.5)
    assert cfg.adapt.strategies == [] and cfg.name == "shift-0.50"
    assert cfg.synthetic.shift.materials == pytest.approx(0.15)
    assert cfg.synthetic.shift.viewpoint == pytest.approx(0.5)
    assert cfg.data.root.endswith("-calibration-shift-0.50")
    assert cfg.results_dir.endswith("calibration")


def test_unlabelled_share_counts_label_holes(tmp_path):
    import numpy as np
    from PIL import Image

    for seq, zeros in (("scene0000_00", 10), ("scene0000_01", 30), ("scene0001_00", 0)):
        folder = tmp_path / "scans" / seq / "label-filt"
        folder.mkdir(parents=True)
        labels = np.ones((10, 10), np.uint16)
        labels.flat[:zeros] = 0
        Image.fromarray(labels).save(folder / "0.png")
    # scene0000: 40 of 200 pixels, scene0001: none → mean over scenes 10 %
    assert calibration.unlabelled_share(tmp_path, list(SCENES)) == pytest.approx(10.0)
