"""Map diagnostics: the frame counter of the class evidence, corrected / broken pixels, the map's
view consistency, their measurements (metrics.csv columns, MLflow keys) and the report's
diagnostics table, on hand-made numbers; and label_scene on a smoke scene."""

from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest

from scenecl.benchmark.pipeline.evaluation import pseudo_label_measurements
from scenecl.benchmark.pipeline.labelling import _diagnostics, correction, mapped_pixels
from scenecl.benchmark.pipeline.measurement import COLUMNS, DIAGNOSTICS, Measurement
from scenecl.benchmark.report import cost, diagnostics, tables
from scenecl.benchmark.report.sources import RunData
from scenecl.benchmark.report.writer import write_report
from scenecl.benchmark.tracking.tracker import measurement_metrics
from scenecl.mapping import evidence


def test_a_voxel_counts_once_per_frame_however_many_pixels_hit_it():
    store = evidence.ClassCounts(0.05, slot_capacity=16)
    a = np.array([[1], [2], [3]], np.int32)
    many = np.repeat(a, 50, axis=1)  # 50 pixels of one frame in one voxel
    store.add(many, np.full(50, 4))
    store.add(many, np.r_[np.full(25, 4), np.full(25, 7)])  # two labels: the dense path
    fresh = np.stack([np.arange(40), np.zeros(40), np.zeros(40)]).astype(np.int32)
    store.add(np.concatenate([a, fresh], axis=1), np.full(41, 2))  # grows past 16 slots
    coords, counts, frames = store.voxels(with_frames=True)
    seen = dict(zip(map(tuple, coords), frames, strict=True))
    assert seen[(1, 2, 3)] == 3
    assert all(seen[(x, 0, 0)] == 1 for x in range(40) if (x, 0, 0) != (1, 2, 3))
    assert counts[list(map(tuple, coords)).index((1, 2, 3))][[1, 3, 6]].tolist() == [1, 75, 25]


def test_majority_share_of_hand_made_counts():
    counts = np.zeros((3, 40), np.uint16)
    counts[0, [0, 5]] = 3, 1  # 3 of 4 votes agree
    counts[1, 2] = 5  # unanimous
    share = evidence.majority_share(counts)
    assert share[:2].tolist() == [0.75, 1.0] and np.isnan(share[2])


def test_corrected_and_broken_pixels():
    gt = np.array([1, 1, 2, 2, 0, 3, 3])
    pred = np.array([1, 2, 2, 3, 1, 3, 1])  # wrong at 1, 3, 6; right at 0, 2, 5
    pse = np.array([1, 1, 3, 3, 2, 0, 3])  # fixes 1 and 6, not 3; breaks 2; 5 undefined
    c = correction(pred, pse, gt)
    assert c["corrected"] == pytest.approx(2 / 3) and c["broken"] == pytest.approx(1 / 3)
    assert correction(gt, gt, np.zeros_like(gt)) == {"corrected": None, "broken": None}


def test_mapped_pixels_and_accuracy_on_a_tiny_case():
    gt = np.array([[1, 1, 2, 2], [0, 3, 3, 3]])
    rendered = np.array([[1, 2, 2, 0], [4, 3, 0, 0]])  # 4 labelled pixels mapped, 3 right
    assert mapped_pixels(rendered, gt).tolist() == [4, 3]
    frames = SimpleNamespace(scene="s", adapt=SimpleNamespace(labels=gt),
                             test=SimpleNamespace(labels=gt))
    d = _diagnostics(frames, {"adapt": rendered, "test": rendered}, None,
                     {"adapt": np.array([4, 3]), "test": np.array([0, 0])},
                     {"voxels": 0, "majority": 0.0, "multi_view": 0})
    assert d["adapt"] == {"mapped_share": 4 / 7, "mapped_accuracy": 3 / 4}
    assert d["test"] == {"mapped_share": 0.0, "mapped_accuracy": None}  # nothing mapped


def labelling(with_network: bool):
    scores = {s: {"accuracy": a, "miou": a / 2} for s, a in (("adapt", 0.8), ("test", 0.7))}
    diag = {"map": {"majority_share": 0.9, "multi_view_share": 0.6},
            "adapt": {"mapped_share": 0.95, "mapped_accuracy": 0.84},
            "test": {"mapped_share": 0.85, "mapped_accuracy": 0.82}}
    if with_network:
        diag["adapt"] |= {"corrected": 0.4, "broken": 0.05}
        diag["test"] |= {"corrected": 0.3, "broken": 0.1}
        diag["pred"] = {s: {"accuracy": a, "miou": a / 2} for s, a in (("adapt", 0.6),
                                                                        ("test", 0.5))}
    return SimpleNamespace(scores=scores, diagnostics=diag)


def test_measurements_carry_the_diagnostics_and_the_labelling_network():
    ms = pseudo_label_measurements(labelling(True), strategy="replay", round=1, scene="s0")
    by = {(m.kind, m.stream): m for m in ms}
    assert set(by) == {("pse", "test"), ("pse", "adapt"), ("pred", "adapt")}
    net = by["pred", "adapt"]
    assert (net.strategy, net.round, net.selection, net.scores["accuracy"]) == \
        ("replay", 1, "last", 0.6)
    row = by["pse", "adapt"].row(run="r", seed=0)
    assert set(DIAGNOSTICS) <= set(COLUMNS) and set(DIAGNOSTICS) <= set(row)
    assert (row["corrected"], row["majority_share"], row["mapped_share"]) == (0.4, 0.9, 0.95)
    assert Measurement.from_row(row).scores["broken"] == 0.05
    # MLflow: <stream>/<score> (what was scored is in the run's tags), every labelling at its
    # round
    batches = measurement_metrics(ms, "s0")
    keys = {k: step for metrics, step in batches for k in metrics}
    assert {"adapt/corrected", "test/broken", "adapt/multi_view_share", "test/mapped_share",
            "adapt/accuracy", "test/accuracy"} <= set(keys)
    assert set(keys.values()) == {1}
    gt = pseudo_label_measurements(labelling(False), strategy="ground_truth", round=0,
                                   scene="s0")
    assert [(m.kind, m.stream) for m in gt] == [("pse", "test"), ("pse", "adapt")]
    keys = {k for metrics, _ in measurement_metrics(gt, "s0") for k in metrics}
    assert "adapt/majority_share" in keys
    assert not any("corrected" in k or "broken" in k for k in keys)  # None: not logged


def row(job, strategy, rnd, kind, stream, acc, scene="s0", **extra):
    eval_scene = "pretrain" if stream == "pretrain_test" else scene
    return {"run": "r", "protocol": "independent", "job": f"{job}__{scene}", "seed": 0,
            "strategy": strategy, "scene": scene, "round": rnd, "kind": kind,
            "selection": "last", "step": 0, "stream": stream, "eval_scene": eval_scene,
            "accuracy": acc, "miou": acc / 2, **extra}


def map_diag(corrected, broken, mapped, mapped_accuracy=0.75):
    return {"majority_share": 0.9, "multi_view_share": 0.6, "mapped_share": mapped,
            "mapped_accuracy": mapped_accuracy, "corrected": corrected, "broken": broken}


def metrics(scene="s0", shift=0.0):
    """A reference job (1-Pred, 1-Pse with its network's adapt row, GT-Pse) and two replay
    rounds whose second labels with round 1's network (2-Pse) and its own (3-Pse)."""
    ref, r1, r2 = "pretrained__r0", "replay__r1", "replay__r2"
    return [
        row(ref, "pretrained", 0, "pred", "test", 0.50 + shift, scene),
        row(ref, "pretrained", 0, "pred", "pretrain_test", 0.70, scene),
        row(ref, "pretrained", 0, "pse", "test", 0.55 + shift, scene, **map_diag(0.3, 0.02, 0.8)),
        row(ref, "pretrained", 0, "pse", "adapt", 0.65, scene, **map_diag(0.4, 0.05, 0.9)),
        row(ref, "pretrained", 0, "pred", "adapt", 0.60, scene),
        row(ref, "ground_truth", 0, "pse", "test", 0.90, scene,
            **map_diag(None, None, 0.85, 0.97)),
        row(ref, "ground_truth", 0, "pse", "adapt", 0.95, scene, **map_diag(None, None, 0.95)),
        row(r1, "replay", 1, "pred", "test", 0.62, scene, wall_s=100.0, grad_steps=10),
        row(r1, "replay", 1, "pred", "pretrain_test", 0.68, scene, wall_s=100.0, grad_steps=10),
        row(r2, "replay", 2, "pred", "test", 0.64, scene, wall_s=90.0, grad_steps=12),
        row(r2, "replay", 2, "pred", "pretrain_test", 0.66, scene, wall_s=90.0, grad_steps=12),
        row(r2, "replay", 1, "pse", "test", 0.63, scene, **map_diag(0.2, 0.03, 0.8)),
        row(r2, "replay", 1, "pse", "adapt", 0.70, scene, **map_diag(0.35, 0.04, 0.9)),
        row(r2, "replay", 1, "pred", "adapt", 0.66, scene, wall_s=90.0),
        row(r2, "replay", 2, "pse", "test", 0.65, scene, **map_diag(0.2, 0.03, 0.8)),
        row(r2, "replay", 2, "pse", "adapt", 0.72, scene, **map_diag(0.3, 0.04, 0.9)),
        row(r2, "replay", 2, "pred", "adapt", 0.69, scene, wall_s=90.0),
    ]


@pytest.fixture
def frame():
    return tables.check_metrics(pd.DataFrame(metrics() + metrics("s1", shift=0.1)))


def test_diagnostics_table_per_scene_and_label_source(frame):
    t = diagnostics.diagnostics_table(frame, scenes=["s1", "s0"])
    assert list(t["scene"]) == ["s1"] * 4 + ["s0"] * 4 + ["mean"] * 4
    assert list(t["labels"][:4]) == ["1-Pse", "2-Pse", "3-Pse", "GT-Pse"]
    s0 = t[t["scene"] == "s0"].set_index("labels")
    assert s0.loc["1-Pse", ["net_adapt", "pse_adapt", "gain_adapt", "net_test", "pse_test",
                            "gain_test", "corrected_adapt", "broken_adapt", "majority_share",
                            "multi_view_share", "mapped_test"]].tolist() == pytest.approx(
        [60, 65, 5, 50, 55, 5, 40, 5, 90, 60, 80])
    # k-Pse is labelled by the network of round k-1: its adapt row, its test row
    assert s0.loc["2-Pse", ["net_adapt", "net_test"]].tolist() == pytest.approx([66, 62])
    assert s0.loc["3-Pse", ["net_adapt", "net_test"]].tolist() == pytest.approx([69, 64])
    assert s0.loc["GT-Pse", ["net_adapt", "corrected_adapt"]].isna().all()
    assert s0.loc["GT-Pse", ["pse_test", "mapped_accuracy_test"]].tolist() == pytest.approx(
        [90, 97])
    mean = t[t["scene"] == "mean"].set_index("labels")
    assert mean.loc["1-Pse", "net_test"] == pytest.approx(55)  # (50 + 60) / 2
    md = diagnostics.to_markdown(t)
    assert "| s0 | 1-Pse | 60.0 | 65.0 | +5.0 | 50.0 | 55.0 | +5.0 | 40.0 | 5.0 |" in md
    assert "- **Corrected**:" in md and "| **mean** | GT-Pse | – |" in md
    assert "| s0 | GT-Pse |" in md and "| 85.0 | 97.0 |" in md
    # a metrics.csv from before mapped_accuracy keeps its table, that column empty
    older = diagnostics.diagnostics_table(frame.drop(columns=["mapped_accuracy"]))
    assert older["mapped_accuracy_test"].isna().all() and older["pse_test"].notna().all()


def test_labelling_network_rows_leave_the_other_tables_alone(frame):
    without = frame[~((frame["kind"] == "pred") & (frame["stream"] == "adapt"))]
    pd.testing.assert_frame_equal(tables.build_table(frame).cells,
                                  tables.build_table(without).cells)
    costs = cost.cost_table(frame).set_index(["strategy", "round"])["methods"]
    assert costs[("replay", 1)] == "2-Pred" and costs[("replay", 2)] == "3-Pred"
    pl = tables.build_table(frame, blocks=(tables.PSEUDO_LABELS,))
    assert {"1-Pred", "2-Pred", "3-Pred", "1-Pse", "2-Pse", "3-Pse"} <= set(
        pl.methods(tables.PSEUDO_LABELS))


def test_report_writes_diagnostics_and_skips_them_for_old_metrics(frame, tmp_path):
    raw = pd.DataFrame(metrics())
    report = write_report(RunData("r", raw, "metrics.csv"), tmp_path / "new")
    assert (tmp_path / "new" / "diagnostics.md").read_text().startswith("## ")
    assert tmp_path / "new" / "diagnostics.csv" in report.files
    old = raw.drop(columns=list(DIAGNOSTICS))
    write_report(RunData("r", old, "metrics.csv"), tmp_path / "old")
    assert (tmp_path / "old" / "table.md").is_file()
    assert not (tmp_path / "old" / "diagnostics.md").exists()


def test_label_scene_diagnostics_on_a_smoke_scene(smoke_cfg, tmp_path):
    """A "network" wrong on a different third of each frame: fused over frames that see a
    surface in different thirds, the map corrects most of it; ground truth is mapped too."""
    from scenecl.benchmark.data.frames import FrameStore
    from scenecl.benchmark.metrics.confusion import ConfusionMatrix
    from scenecl.benchmark.pipeline.labelling import label_scene

    frames = FrameStore(smoke_cfg).scene("scene0000")

    def corrupt(labels):
        out = labels.copy()
        w = out.shape[2] // 3
        for i, frame in enumerate(out):
            part = frame[:, i % 3 * w: (i % 3 + 1) * w]
            part[part > 0] = part[part > 0] % 40 + 1  # another class
        return out

    preds = {id(a.images): corrupt(a.labels) for a in (frames.adapt, frames.test)}
    pl = label_scene(frames, lambda x: preds[id(x)], smoke_cfg.mapping, tmp_path, "corrupt")
    d = pl.diagnostics
    cm = ConfusionMatrix()
    cm.update(preds[id(frames.adapt.images)], frames.adapt.labels)
    assert d["pred"]["adapt"]["accuracy"] == pytest.approx(cm.compute()["accuracy"])
    assert d["adapt"]["corrected"] > 0.5 and d["adapt"]["broken"] < 0.2
    assert set(d["test"]) == {"corrected", "broken", "mapped_share", "mapped_accuracy"}
    assert 0.5 < d["map"]["majority_share"] < 1 and 0 < d["map"]["multi_view_share"] <= 1
    cached = label_scene(frames, lambda x: pytest.fail("not cached"), smoke_cfg.mapping,
                         tmp_path, "corrupt")
    assert cached.diagnostics == d and cached.scores == pl.scores
    gt = label_scene(frames, None, smoke_cfg.mapping, tmp_path, "gt")
    assert set(gt.diagnostics) == {"map", "adapt", "test"}
    assert "corrected" not in gt.diagnostics["adapt"]
    # GT-Pse fills nothing (fallback "ignore"): what the map defines is what it covers
    for split in ("adapt", "test"):
        diag = gt.diagnostics[split]
        assert diag["mapped_share"] == pytest.approx(gt.scores[split]["coverage"])
        # and what is right is right where it mapped: accuracy = mapped share x mapped accuracy
        assert gt.scores[split]["accuracy"] == pytest.approx(
            diag["mapped_share"] * diag["mapped_accuracy"])
        assert diag["mapped_accuracy"] > gt.scores[split]["accuracy"]
    # a network's pseudo-labels are scored where mapped before the fallback fills the rest
    cm = ConfusionMatrix()
    cm.update(pl.test, frames.test.labels)
    assert d["test"]["mapped_accuracy"] != pytest.approx(cm.compute()["accuracy"])
    assert gt.diagnostics["map"]["majority_share"] > d["map"]["majority_share"]


def test_pseudo_label_cache_is_keyed_by_the_data_not_its_path(smoke_cfg):
    """Data regenerated in the same folder (other settings) must not hit the old labels."""
    import os

    from scenecl.benchmark.data.frames import FrameStore
    from scenecl.benchmark.pipeline.labelling import cache_key

    frames = FrameStore(smoke_cfg).scene("scene0000")
    size = frames.adapt.images.shape[1:3]
    before = cache_key(frames, "net", smoke_cfg.mapping, size)
    ref = frames.adapt.refs[0]
    depth = frames.reader.sequence(ref.scene_dir).path("depth", ref.name)
    st = depth.stat()
    try:
        os.utime(depth, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
        assert cache_key(frames, "net", smoke_cfg.mapping, size) != before
    finally:
        os.utime(depth, ns=(st.st_atime_ns, st.st_mtime_ns))
    assert cache_key(frames, "net", smoke_cfg.mapping, size) == before
