"""Bad input gets one line that names the file and says what to do (exit code 2); tolerated data
problems are counted and warned about once per scene. Tiny ScanNet-layout scenes, built here."""

from __future__ import annotations

import csv
import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from scenecl.benchmark.cli import main
from scenecl.benchmark.cli import pretrain as pretrain_command
from scenecl.benchmark.config import ModelConfig, load_config
from scenecl.benchmark.data.cache import load_frames, merge_issues
from scenecl.benchmark.data.scannet import (
    LABELS_TSV,
    ScanNetReader,
    ScanNetScene,
    read_label_table,
)
from scenecl.benchmark.data.splits import FrameRef
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.metrics.confusion import ConfusionMatrix, NothingToScoreError
from scenecl.benchmark.models.checkpoint import (
    CorruptCheckpointError,
    NonFiniteWeightsError,
    load_checkpoint,
    save_checkpoint,
)
from scenecl.benchmark.models.pretrained import pretrain_dir
from scenecl.benchmark.models.registry import build_model
from scenecl.benchmark.pipeline import pretraining as pretrain

H, W = 24, 32  # colour, depth and labels share this size
TSV = "id\tnyu40id\n1\t1\n2\t2\n"


def make_scene(root: Path, frames: int = 4, *, depth_mm: int = 1000, left: int = 1,
               right: int = 2, tsv: str = TSV, invalid=()) -> Path:
    """``<root>/scans/scene0000_00``: a wall 1 m in front of a camera sliding sideways; the
    label images hold raw id ``left`` on the left half and ``right`` on the right one."""
    d = root / "scans" / "scene0000_00"
    for sub in ("color", "depth", "pose", "intrinsic", "label-filt"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    K = np.array([[20.0, 0, W / 2, 0], [0, 20, H / 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.savetxt(d / "intrinsic" / "intrinsic_color.txt", K)
    np.savetxt(d / "intrinsic" / "intrinsic_depth.txt", K)
    rng = np.random.default_rng(0)
    for i in range(frames):
        Image.fromarray(rng.integers(0, 255, (H, W, 3), np.uint8)).save(d / "color" / f"{i}.jpg")
        Image.fromarray(np.full((H, W), depth_mm, np.uint16)).save(d / "depth" / f"{i}.png")
        pose = np.eye(4)
        pose[0, 3] = 0.02 * i
        np.savetxt(d / "pose" / f"{i}.txt", np.full((4, 4), -np.inf) if i in invalid else pose)
        raw = np.full((H, W), left, np.uint16)
        raw[:, W // 2:] = right
        Image.fromarray(raw).save(d / "label-filt" / f"{i}.png")
    (root / LABELS_TSV).write_text(tsv)
    return d


def reader_of(scene: Path) -> ScanNetReader:
    """The ScanNet reader of the data ``scene`` (a folder ``<root>/scans/<seq>``) is part of."""
    return ScanNetReader(load_config(None, ["data.source=scannet",
                                            f"data.root={scene.parent.parent}"]))


def write_predictions(scene_dir: Path, out: Path, value: int | None = None) -> Path:
    """Predictions = the ground truth (or ``value`` everywhere) for every frame."""
    scene = ScanNetScene(scene_dir)
    out.mkdir(parents=True, exist_ok=True)
    for n in scene.frames:
        pred = np.full((H, W), value, np.uint8) if value is not None else scene.label(n)
        Image.fromarray(pred).save(out / f"{n}.png")
    return out


def cli(capsys, *argv) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def one_line_error(rc: int, err: str, *needles: str) -> str:
    """The project's error contract: exit code 2, one line on stderr, no traceback. (What a
    terminal shows: progress bars that cleared their line with a carriage return are gone.)"""
    assert rc == 2, err
    assert "Traceback" not in err
    lines = [ln.rsplit("\r", 1)[-1] for ln in err.split("\n")]
    lines = [ln for ln in lines if ln.strip()]
    assert len(lines) == 1, err
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def warnings_of(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]


def small_checkpoint(path: Path, nan: bool = False) -> Path:
    model = build_model(ModelConfig())
    if nan:
        with torch.no_grad():
            next(model.parameters()).fill_(float("nan"))
    return save_checkpoint(path, model, ModelConfig(), (64, 96))


# -- 1. damaged checkpoints: the file, and the remedy of whoever made it ----------------------
def test_corrupt_run_checkpoint_says_rerun_the_run(tmp_path, capsys):
    run_dir = tmp_path / "runs" / "r"
    (run_dir / "jobs").mkdir(parents=True)
    (run_dir / "config.yaml").write_text("name: r\n")
    path = small_checkpoint(run_dir / "checkpoints" / "replay__scene0000__r1__s0.pt")
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # a copy cut short
    with pytest.raises(CorruptCheckpointError) as e:
        load_checkpoint(path)
    assert isinstance(e.value, UserError) and e.value.path == path  # the runner's hook
    msg = str(e.value)
    assert str(path) in msg and "truncated" in msg
    assert "rerun the same `scenecl run` command" in msg and "replay__scene0000__r1__s0" in msg
    assert "scenecl pretrain" not in msg and "\n" not in msg

    scene = make_scene(tmp_path / "data")
    rc, _, err = cli(capsys, "evaluate", "--checkpoint", path, "--scene", scene)
    one_line_error(rc, err, str(path), "rerun the same `scenecl run`")


def _pretrain_cli(tmp_path, monkeypatch, capsys):
    """`scenecl pretrain` with a stand-in for the training (it writes a fresh network)."""
    overrides = [f"data.cache_dir={tmp_path / 'cache'}", f"runs_dir={tmp_path / 'runs'}",
                 "pretrain.log_mlflow=false"]
    cfg = load_config("smoke", overrides)
    trained = []

    def fake_train(cfg, out, tracking_uri=None):
        trained.append(not (out / "last.pt").exists())
        model = build_model(cfg.model)
        return save_checkpoint(out / "model.pt", model, cfg.model, cfg.data.image_size)

    monkeypatch.setattr(pretrain, "train", fake_train)
    monkeypatch.setattr(pretrain_command, "_gap_rows", lambda *a: [])
    folder = pretrain_dir(cfg)
    folder.mkdir(parents=True)

    def run():
        return cli(capsys, "pretrain", "--config", "smoke", *overrides)

    return folder, trained, run


def test_truncated_cached_network_is_rebuilt_with_a_warning(tmp_path, monkeypatch, capsys,
                                                            caplog):
    folder, trained, run = _pretrain_cli(tmp_path, monkeypatch, capsys)
    model = small_checkpoint(folder / "model.pt")
    model.write_bytes(model.read_bytes()[:1000])  # truncated
    rc, out, err = run()
    assert rc == 0, err
    assert trained == [True]  # rebuilt, without --force
    assert any(str(model) in w and "damaged" in w for w in warnings_of(caplog))
    load_checkpoint(model)  # a good one now
    assert run()[0] == 0 and trained == [True]  # and reused from then on


def test_damaged_resume_file_is_discarded_and_training_restarts(tmp_path, monkeypatch, capsys,
                                                                caplog):
    folder, trained, run = _pretrain_cli(tmp_path, monkeypatch, capsys)
    (folder / "last.pt").write_text("garbage\n")
    rc, _, err = run()
    assert rc == 0, err
    assert trained == [True]  # train() started without the damaged last.pt
    assert any(str(folder / "last.pt") in w and "first epoch" in w for w in warnings_of(caplog))


def test_nan_weights_are_refused_naming_the_file(tmp_path, monkeypatch, capsys):
    path = small_checkpoint(tmp_path / "diverged.pt", nan=True)
    with pytest.raises(NonFiniteWeightsError, match="diverged.pt.*NaN"):
        load_checkpoint(path)
    scene = make_scene(tmp_path / "data")
    rc, _, err = cli(capsys, "evaluate", "--checkpoint", path, "--scene", scene)
    one_line_error(rc, err, str(path), "NaN or infinite weights")
    # a cached network with NaN weights is not retrained in a loop: the same training diverges
    folder, trained, run = _pretrain_cli(tmp_path / "p", monkeypatch, capsys)
    small_checkpoint(folder / "model.pt", nan=True)
    rc, _, err = run()
    one_line_error(rc, err, str(folder / "model.pt"), "NaN")
    assert trained == []


# -- 2. a file that is not a checkpoint at all -------------------------------------------------
@pytest.mark.parametrize("name,content,found", [
    ("notes.txt", b"my best network\n", "a text file"),
    ("metrics.csv", b"job,accuracy\nx,0.5\n", "'job,accuracy'"),
    ("empty.pt", b"", "an empty file"),
])
def test_evaluate_on_a_file_that_is_not_a_checkpoint(tmp_path, capsys, name, content, found):
    scene = make_scene(tmp_path / "data")
    path = tmp_path / name
    path.write_bytes(content)
    rc, _, err = cli(capsys, "evaluate", "--checkpoint", path, "--scene", scene)
    one_line_error(rc, err, f"{path} is not a checkpoint but", found,
                   "a checkpoint is the .pt file that `scenecl pretrain` or `scenecl run` writes")


# -- 3. the label tsv: which line and column is wrong -----------------------------------------
@pytest.mark.parametrize("tsv,where", [
    ("id\tnyu40id\n1\t1\n-3\t2\n", "line 3, column 'id': '-3'"),
    ("id\tnyu40id\n1\t1\n2\tchair\n", "line 3, column 'nyu40id': 'chair'"),
    ("id\tnyu40id\n1.5\t1\n2\t2\n", "line 2, column 'id': '1.5'"),
    ("id\tnyu40id\n1\t41\n2\t2\n", "line 2, column 'nyu40id': '41'"),
    ("id\tnyu40id\n1\t-1\n2\t2\n", "line 2, column 'nyu40id': '-1'"),
])
def test_label_tsv_names_the_bad_row_and_column(tmp_path, capsys, tsv, where):
    scene = make_scene(tmp_path / "data", tsv=tsv)
    pred = write_predictions(make_scene(tmp_path / "good"), tmp_path / "pred")
    rc, _, err = cli(capsys, "evaluate", "--pred", pred, "--scene", scene)
    one_line_error(rc, err, str(tmp_path / "data" / LABELS_TSV), where)


def test_label_tsv_empty_nyu40id_is_unlabeled(tmp_path):
    (tmp_path / "t.tsv").write_text("id\traw\tnyu40id\n1\twall\t1\n\n7\tlamp\t\n")
    table = read_label_table(tmp_path / "t.tsv")
    assert table.lut[1] == 1 and table.lut[7] == 0 and table.known[7] and not table.known[3]


# -- 4. no frames ----------------------------------------------------------------------------
def test_empty_or_missing_color_folder_is_named(tmp_path, capsys):
    scene = make_scene(tmp_path / "data")
    for f in (scene / "color").iterdir():
        f.unlink()
    rc, _, err = cli(capsys, "pseudo-label", "--scene", scene, "--labels", "gt",
                     "--out", tmp_path / "out")
    one_line_error(rc, err, str(scene / "color"), "no colour frames", "empty")
    shutil.rmtree(scene / "color")
    rc, _, err = cli(capsys, "evaluate", "--pred", tmp_path, "--scene", scene)
    one_line_error(rc, err, str(scene / "color"), "does not exist")


# -- 5. tolerated data problems: counted, warned about once per scene -------------------------
def test_tolerated_problems_are_counted_and_warned_once(tmp_path, caplog):
    scene = make_scene(tmp_path / "data", tsv=TSV + "5\t\n")  # nyu40id left empty: unlabeled
    for i in (0, 1):  # a raw id the tsv does not list
        raw = np.asarray(Image.open(scene / "label-filt" / f"{i}.png")).copy()
        raw[:3, :4] = 999
        raw[3, :2] = 5
        Image.fromarray(raw).save(scene / "label-filt" / f"{i}.png")
    (scene / "color" / "2.jpg").rename(scene / "color" / "2.JPG")  # accepted, counted
    Image.fromarray(np.full((H, W), 200, np.uint8)).save(scene / "depth" / "3.png")  # 8-bit
    refs = [FrameRef(str(scene), str(i)) for i in range(4)]
    desc = f"frames of {tmp_path.name}"
    reader = reader_of(scene)
    arrays = load_frames(reader, refs, (H, W), tmp_path / "cache", desc=desc)
    expected = {"label_frames_unmapped": 2, "label_pixels_unmapped": 24,
                "label_pixels_mapped_to_0": 4, "files_unexpected_extension": 1,
                "depth_8bit_frames": 1}
    assert arrays.issues == {"scene0000_00": expected} and arrays.issue_counts == expected
    assert len(arrays) == 4 and (arrays.labels[0, :3, :4] == 0).all()  # unmapped → unlabeled
    (warning,) = [w for w in warnings_of(caplog) if desc in w]
    for part in ("scene0000_00", "999", "24 pixels", "2 of 4 label images",
                 "color/2.JPG", "1 of 4 depth PNGs are 8-bit", "4 label pixels"):
        assert part in warning, (part, warning)
    # from the cache: the same counts, and no second warning in this process
    again = load_frames(reader, refs, (H, W), tmp_path / "cache", desc=desc)
    assert again.issues == arrays.issues
    assert len([w for w in warnings_of(caplog) if desc in w]) == 1

    (scene / "label-filt" / "1.png").unlink()
    skipped = load_frames(reader, refs, (H, W), tmp_path / "cache", "skip", desc=desc)
    assert len(skipped) == 3 and skipped.issue_counts["frames_skipped"] == 1
    assert skipped.issue_counts["label_frames_unmapped"] == 1
    merged = merge_issues(arrays, skipped)["scene0000_00"]  # what a job's record keeps
    assert merged["label_frames_unmapped"] == 3 and merged["frames_skipped"] == 1


def test_mapped_to_0_alone_is_counted_not_warned(tmp_path, caplog):
    scene = make_scene(tmp_path / "data", right=5, tsv=TSV + "5\t0\n")
    refs = [FrameRef(str(scene), str(i)) for i in range(4)]
    arrays = load_frames(reader_of(scene), refs, (H, W), tmp_path / "cache",
                         desc=f"frames of {tmp_path.name}")
    assert arrays.issue_counts == {"label_pixels_mapped_to_0": 4 * H * W // 2}
    assert not warnings_of(caplog)


def test_evaluate_reports_data_issues(tmp_path, capsys, caplog):
    scene = make_scene(tmp_path / "data", right=999)
    pred = write_predictions(make_scene(tmp_path / "good"), tmp_path / "pred")
    rc, out, err = cli(capsys, "evaluate", "--pred", pred, "--scene", scene, "--json")
    assert rc == 0, err
    s = json.loads(out)
    assert s["data_issues"] == {"label_frames_unmapped": 4, "label_pixels_unmapped": 4 * H * W // 2}
    assert s["pixels"] == 4 * H * W // 2
    (warning,) = warnings_of(caplog)
    assert "scene0000_00" in warning and "999" in warning


# -- 6. nothing to score ---------------------------------------------------------------------
def test_confusion_matrix_zero_pixels_error_only_when_asked():
    assert ConfusionMatrix().compute()["accuracy"] == 0.0  # metrics of an empty batch
    with pytest.raises(NothingToScoreError, match="my frames: nothing to score"):
        ConfusionMatrix().compute(what="my frames")
    cm = ConfusionMatrix().update(np.zeros(4, np.uint8), np.ones(4, np.uint8))
    assert cm.compute(ignore_undefined=True)["pixels"] == 0
    with pytest.raises(NothingToScoreError, match="predicted 0"):
        cm.compute(ignore_undefined=True, what="x")


def test_evaluate_over_zero_labelled_pixels_is_an_error(tmp_path, capsys):
    unlabeled = make_scene(tmp_path / "a", left=0, right=0)
    pred = write_predictions(make_scene(tmp_path / "good"), tmp_path / "pred")
    rc, _, err = cli(capsys, "evaluate", "--pred", pred, "--scene", unlabeled)
    one_line_error(rc, err, str(pred), str(unlabeled), "nothing to score", "label-filt")

    unlisted = make_scene(tmp_path / "b", left=998, right=999)
    rc, _, err = cli(capsys, "evaluate", "--pred", pred, "--scene", unlisted, "--json")
    one_line_error(rc, err, "nothing to score", "does not list", "998")

    scene = make_scene(tmp_path / "c")
    undefined = write_predictions(scene, tmp_path / "undefined", value=0)
    rc, _, err = cli(capsys, "evaluate", "--pred", undefined, "--scene", scene,
                     "--ignore-undefined")
    one_line_error(rc, err, str(undefined), "predicted 0 (undefined)")


# -- 7. pseudo-label output that `scenecl evaluate` reads ------------------------------------
def test_pseudo_label_output_is_scored_by_evaluate(tmp_path, capsys):
    scene = make_scene(tmp_path / "data", frames=5, invalid=[4])
    out = tmp_path / "out"
    rc, printed, err = cli(capsys, "pseudo-label", "--scene", scene, "--labels", "gt",
                           "--out", out)
    assert rc == 0, err
    assert f"--pred {out / 'labels'}" in printed
    assert sorted(p.name for p in (out / "labels").iterdir()) == [f"{i}.png" for i in range(4)]
    for extra in ("preview.png", "mesh.ply", "confidence.ply", "summary.json"):
        assert (out / extra).is_file()
    assert not list(out.glob(".*"))  # no temporary folder left
    summary = json.loads((out / "summary.json").read_text())
    assert summary["labels_dir"] == "labels" and summary["data_issues"] == {}

    rc, printed, err = cli(capsys, "evaluate", "--pred", out / "labels", "--scene", scene,
                           "--json")
    assert rc == 0, err
    assert json.loads(printed)["frames"] == 4
    rc, _, err = cli(capsys, "evaluate", "--pred", out, "--scene", scene)
    one_line_error(rc, err, f"--pred {out / 'labels'}")
    rc, _, err = cli(capsys, "pseudo-label", "--scene", scene, "--labels", f"pred:{out}",
                     "--out", tmp_path / "again")
    one_line_error(rc, err, f"pred:{out / 'labels'}")


def test_pseudo_label_refuses_an_out_folder_with_an_older_result(tmp_path, capsys):
    scene = make_scene(tmp_path / "data")
    out = tmp_path / "out"
    assert cli(capsys, "pseudo-label", "--scene", scene, "--labels", "gt", "--out", out)[0] == 0
    before = {p: p.stat().st_mtime_ns for p in (out / "labels").iterdir()}
    rc, _, err = cli(capsys, "pseudo-label", "--scene", scene, "--labels", "gt", "--out", out)
    one_line_error(rc, err, str(out), "earlier result", "pick a new or empty folder")
    assert {p: p.stat().st_mtime_ns for p in (out / "labels").iterdir()} == before
    old = tmp_path / "old-layout"  # frame PNGs directly in the folder, as older versions wrote
    old.mkdir()
    Image.fromarray(np.zeros((H, W), np.uint8)).save(old / "17.png")
    rc, _, err = cli(capsys, "pseudo-label", "--scene", scene, "--labels", "gt", "--out", old)
    one_line_error(rc, err, str(old), "17.png")


# -- 8. messages that say what happened ------------------------------------------------------
def test_nothing_fused_says_why_with_counts(tmp_path, capsys):
    no_depth = make_scene(tmp_path / "a", depth_mm=0, invalid=[3])
    rc, _, err = cli(capsys, "pseudo-label", "--scene", no_depth, "--labels", "gt",
                     "--out", tmp_path / "out-a")
    line = one_line_error(rc, err, "no frame could be fused", "of its 4 frames",
                          "1 have an invalid (-inf) pose", "3 have no depth reading within")
    assert "above" not in line

    eight_bit = make_scene(tmp_path / "b")
    for i in range(4):
        Image.fromarray(np.full((H, W), 50, np.uint8)).save(eight_bit / "depth" / f"{i}.png")
    rc, _, err = cli(capsys, "pseudo-label", "--scene", eight_bit, "--labels", "gt",
                     "--out", tmp_path / "out-b")
    one_line_error(rc, err, "4 have no depth reading", "4 of them 8-bit depth PNGs")

    no_pose = make_scene(tmp_path / "c", invalid=[0, 1, 2, 3])
    rc, _, err = cli(capsys, "pseudo-label", "--scene", no_pose, "--labels", "gt",
                     "--out", tmp_path / "out-c")
    one_line_error(rc, err, "no frame has a valid pose", "4 have an invalid (-inf) pose")


def test_empty_metrics_after_a_run_says_what_the_run_recorded(tmp_path, capsys):
    from scenecl.benchmark.pipeline.measurement import COLUMNS

    results = tmp_path / "results"
    (results / "r").mkdir(parents=True)
    with open(results / "r" / "metrics.csv", "w", newline="") as f:
        csv.writer(f).writerow(COLUMNS)
    rc, _, err = cli(capsys, "report", "--run", "r", "--results-dir", results)
    one_line_error(rc, err, "metrics.csv has no rows", "not written by a finished `scenecl run`")

    jobs = tmp_path / "runs" / "r" / "jobs"
    jobs.mkdir(parents=True)
    (results / "r" / "config.yaml").write_text(f"runs_dir: {tmp_path / 'runs'}\n")
    (jobs / "pretrained__scene0000__r0__s0.json").write_text(json.dumps(
        {"rows": [], "data_issues": {"scene0000_00": {"frames_skipped": 3}}}))
    rc, _, err = cli(capsys, "report", "--run", "r", "--results-dir", results)
    line = one_line_error(rc, err, "1 job record(s)", str(jobs), "frames_skipped 3")
    assert "to fill it" not in line
