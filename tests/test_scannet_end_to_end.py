"""``scenecl run --config configs/scannet.yaml`` end to end on a tiny export in ScanNet's official
layout (tests/scannet_export.py): the paper's protocol with ``data.source: scannet``, epochs and
resolution shrunk by CLI overrides.

The export has what real ScanNet has and the synthetic generator does not: 1296×968 colour and
640×480 depth with their own intrinsics, raw ScanNet label ids (some above 255, some sharing a
NYU40 class, one mapped to nothing, one absent from the tsv), several sequences per scene,
pre-training scenes that must be picked by ``pretrain_scene_range``, ``-inf`` poses and a frame
whose depth file is missing (the preset skips bad frames).
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import scannet_export as export  # tests/ is on sys.path (rootdir-relative test modules)
from in_process import scenecl
from stores import empty_store

REPO = Path(__file__).resolve().parents[1]
PRESET = REPO / "configs" / "scannet.yaml"
RUN = "scannet-e2e"
SCENES = ["scene0000", "scene0001"]

# sequence: frames, invalid (-inf) poses, frames without a depth file
ADAPTATION = {
    "scene0000_00": (14, (5,), (2,)),
    "scene0001_00": (12, (3, 7), ()),
    "scene0001_01": (8, (), ()),
}
PRETRAIN = {"scene0011_00": (10, (4,), ()), "scene0012_00": (10, (), ()),
            "scene0013_00": (10, (), ())}  # fmt: skip
# present but never used: scene0004 is an adaptation scene of the preset (not of this run, but
# below the range), scene0707 is above the preset's pretrain_scene_range [11, 706]
OUT_OF_RANGE = {"scene0004_00": (3, (), ()), "scene0707_00": (3, (), ())}


def expected_split(frames: int, invalid: tuple, missing: tuple, fraction: float = 0.8):
    """(adapt, test) frame names of a sequence as the protocol makes them: valid poses, the
    first 80% adapt; a frame whose depth is missing is then dropped (on_bad_frame: skip)."""
    valid = [str(i) for i in range(frames) if i not in invalid]
    cut = int(round(len(valid) * fraction))
    drop = {str(i) for i in missing}
    return [n for n in valid[:cut] if n not in drop], [n for n in valid[cut:] if n not in drop]


@pytest.fixture(scope="module")
def scannet_run(tmp_path_factory, store_template):
    tmp = tmp_path_factory.mktemp("scannet-e2e")
    empty_store(tmp / "runs", store_template)
    root = tmp / "scannet"
    root.mkdir()
    export.write_label_tsv(root)
    for name, (n, invalid, missing) in {**ADAPTATION, **PRETRAIN, **OUT_OF_RANGE}.items():
        export.write_sequence(root, name, n, invalid, missing)
    overrides = [
        f"data.root={root}", f"data.cache_dir={tmp / 'cache'}",
        f"runs_dir={tmp / 'runs'}", f"results_dir={tmp / 'results'}",
        f"data.scenes=[{', '.join(SCENES)}]",
        "data.image_size=[64, 96]", "data.frame_step=1", "data.pretrain_frame_step=1",
        "device=cpu", "mapping.device=cpu",
        # 2 epochs of batch 8 (4 steps) only learn the majority class, and then every adapted
        # network predicts as 1-Pred does: 75 steps of batch 4 learn the categories (~5 s)
        "pretrain.epochs=15", "pretrain.schedule_epochs=15", "pretrain.batch_size=4",
        "pretrain.log_mlflow=false",
        "adapt.epochs=1", "adapt.urma.epochs=1",
    ]  # fmt: skip
    proc = scenecl(None, "run", "--config", PRESET, "--run-name", RUN, *overrides, cwd=tmp)
    return tmp, root, proc


def _rows(path: Path) -> list[dict]:
    with path.open() as f:
        return list(csv.DictReader(f))


def _method(r: dict) -> str:
    from scenecl.benchmark.report.names import display_name

    return display_name(r["strategy"], int(r["round"]), r["kind"], r["selection"])


def test_preset_runs_on_an_official_layout_export(scannet_run):
    tmp, root, proc = scannet_run
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, log[-6000:]
    results = tmp / "results" / RUN

    # the shipped preset, with only the overrides: the paper's protocol on ScanNet
    import yaml

    cfg = yaml.safe_load((results / "config.yaml").read_text())
    assert cfg["data"]["source"] == "scannet" and cfg["data"]["on_bad_frame"] == "skip"
    assert cfg["data"]["pretrain_scene_range"] == [11, 706]
    assert cfg["adapt"]["strategies"] == ["finetune", "replay", "urma"]

    # metrics.csv: every column of the paper's table, on both streams, for both scenes
    rows = _rows(results / "metrics.csv")
    got = {(_method(r), r["stream"], r["scene"]) for r in rows}
    for scene in SCENES:
        for m in ("1-Pred", "URMA", "2-FT", "2-Pred", "3-Pred"):
            assert (m, "test", scene) in got, (m, scene)
            assert (m, "pretrain_test", scene) in got, (m, scene)
        for m in ("1-Pse", "2-Pse", "3-Pse", "GT-Pse"):
            assert (m, "test", scene) in got and (m, "adapt", scene) in got, (m, scene)
    assert {r["strategy"] for r in rows} == {"pretrained", "ground_truth", "finetune", "replay",
                                             "urma"}  # fmt: skip
    for r in rows:
        assert 0.0 <= float(r["accuracy"]) <= 1.0 and 0.0 <= float(r["miou"]) <= 1.0

    # geometry, intrinsics, poses and the raw-id mapping agree: ground truth fused in 3D and
    # rendered back reproduces the labels of the frames that built the map, and of the test
    # frames (which look at the same walls again). Chance (the majority class, wall) is about
    # 0.6; a wrong id mapping, camera or pose convention scores far lower.
    for scene in SCENES:
        for stream, least in (("adapt", 0.9), ("test", 0.8)):
            gt = [float(r["accuracy"]) for r in rows
                  if _method(r) == "GT-Pse" and r["stream"] == stream and r["scene"] == scene]
            assert len(gt) == 1 and gt[0] > least, (scene, stream, gt)
    # and the networks learnt: every adapted one predicts differently from 1-Pred somewhere
    score = {(_method(r), r["scene"]): float(r["accuracy"]) for r in rows
             if r["stream"] == "test" and r["kind"] == "pred"}
    for m in {m for m, _ in score} - {"1-Pred"}:
        assert any(abs(score[m, s] - score["1-Pred", s]) > 1e-4 for s in SCENES), m

    # bad frames: -inf poses and the missing depth file were skipped and the run says so
    for scene in SCENES:
        counts = {(int(r["train_frames"]), int(r["test_frames"]))
                  for r in rows if r["strategy"] == "pretrained" and r["scene"] == scene}
        seqs = [spec for name, spec in ADAPTATION.items() if name.startswith(scene)]
        dropped = [expected_split(*spec) for spec in seqs]
        # a frame without depth cannot be fused; it may still be trained on, on the labels the
        # map renders at its pose (not dropped), or be left out altogether (dropped)
        kept = [expected_split(n, invalid, ()) for n, invalid, _ in seqs]
        allowed = {(sum(len(a) for a, _ in x), sum(len(t) for _, t in x)) for x in (dropped, kept)}
        assert len(counts) == 1 and counts <= allowed, (scene, counts, allowed)
    for name, (_, invalid, _) in {**ADAPTATION, **PRETRAIN}.items():
        if invalid:
            assert f"{name}: skipping {len(invalid)} frame(s) with invalid pose" in log, name
    missing = root / "scans" / "scene0000_00" / "depth" / "2.png"
    assert any("skipping" in line and str(missing) in line for line in log.splitlines()), \
        "the missing depth file was not reported as skipped"

    # the frames the run trained and tested on (read back from its frame cache): the raw ids
    # went through the tsv (not used as NYU40 ids), at colour resolution, then resized
    from PIL import Image

    from scenecl.benchmark.config import load_config
    from scenecl.benchmark.data.frames import FrameStore
    from scenecl.mapping.camera import resize_labels

    store = FrameStore(load_config(results / "config.yaml"))
    arrays = [a for s in SCENES for a in (store.scene(s).adapt, store.scene(s).test)]
    arrays.append(store.pretrain("train"))
    for a in arrays:
        for ref, labels in zip(a.refs, a.labels, strict=True):
            raw = np.asarray(Image.open(Path(ref.scene_dir) / "label-filt" / f"{ref.name}.png"))
            assert np.array_equal(labels, resize_labels(export.nyu40(raw), labels.shape)), ref
    used = {(r.sequence, r.name) for a in arrays for r in a.refs}
    assert ("scene0000_00", "5") not in used and ("scene0001_00", "7") not in used  # -inf
    assert set(np.unique(np.concatenate([np.unique(a.labels) for a in arrays]))) <= set(
        export.NYU40_OF_RAW.values())

    # the pre-training pool: scenes inside pretrain_scene_range only, scene-disjoint, no
    # frame with an invalid pose
    (manifest,) = (tmp / "cache" / "splits").glob("pretrain-*.json")
    m = json.loads(manifest.read_text())
    assert sorted(m["train_scenes"] + m["test_scenes"]) == ["scene0011", "scene0012",
                                                            "scene0013"]  # fmt: skip
    assert len(m["test_scenes"]) == 1
    pool = {(Path(d).name, n) for d, n in m["train"] + m["test"]}
    assert len(pool) == sum(n - len(inv) for n, inv, _ in PRETRAIN.values())
    assert ("scene0011_00", "4") not in pool


def test_report_has_the_paper_tables(scannet_run):
    tmp, _, proc = scannet_run
    assert proc.returncode == 0, (proc.stdout + proc.stderr)[-3000:]
    results = tmp / "results" / RUN
    for name in ("table.md", "table.tex", "table.csv", "paper.md", "stats.md", "cost.md",
                 "findings.md", "findings.csv"):
        assert (results / name).stat().st_size > 0, name

    md = (results / "table.md").read_text()
    for header in ("1-Pred", "1-Pse", "URMA (oracle)", "2-FT", "2-Pred", "2-Pse", "3-Pred",
                   "3-Pse", "GT-Pse", "Gen. 1-Pred", "Gen. 2-Pred"):  # fmt: skip
        assert f" {header} |" in md, header
    for row in (*SCENES, "**AVG**"):
        assert f"| {row} |" in md, row
    assert "## Pseudo-labels on the adaptation frames" in md

    tex = (results / "table.tex").read_text()
    assert r"\begin{tabular}" in tex and r"\multicolumn" in tex and "scene0000" in tex

    with (results / "table.csv").open() as f:
        table = list(csv.DictReader(f))
    assert [(r["metric"], r["scene"]) for r in table] == [
        (m, s) for m in ("accuracy", "miou") for s in (*SCENES, "AVG")]
    for col in ("Adaptation:1-Pred", "Adaptation:GT-Pse", "Adaptation:URMA", "Adaptation:3-Pred",
                "Generalization:1-Pred", "Generalization:2-FT"):  # fmt: skip
        assert col in table[0], col
        assert all(np.isfinite(float(r[col])) for r in table), col

    # ours next to the paper's published numbers: scenes matched by position, every method of
    # the published table, "ours / paper (Δ)" cells
    paper = (results / "paper.md").read_text()
    assert "next to Frey et al. 2022" in paper and "## The published table" in paper
    assert "| scene0000 = 1 |" in paper and "| scene0001 = 2 |" in paper
    assert "this run has 2 scene(s), the paper 5" in paper
    for section in ("Adaptation, accuracy", "Generalization, accuracy", "Adaptation, mIoU",
                    "Generalization, mIoU"):  # fmt: skip
        assert f"### {section} (%)" in paper, section
    for m in ("1-Pred", "1-Pse", "URMA (oracle)", "2-FT", "2-Pred", "3-Pse", "GT-Pse"):
        assert f" {m} |" in paper, m
    assert " / 94.8 (" in paper  # GT-Pse accuracy of scene 1 in the paper
