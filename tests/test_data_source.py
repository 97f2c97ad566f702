"""``data.source: package.module:Reader``: the reader of docs/extending/dataset.md (its code read
from the page) reads the smoke data written in its own layout, gives the frames the synthetic
reader gives, and runs the benchmark end to end; a ``data.source`` that does not import or names
no reader stops ``scenecl run`` before any work, with one line."""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from conftest import smoke_config  # tests/ is on sys.path
from in_process import scenecl
from PIL import Image
from stores import empty_store
from test_bad_data import one_line_error
from test_docs import docs_block, package

from scenecl.benchmark.cli import main
from scenecl.benchmark.config import load_config, save_config
from scenecl.benchmark.data.cache import load_frames
from scenecl.benchmark.data.reader import open_reader
from scenecl.benchmark.data.splits import adaptation_split
from scenecl.benchmark.errors import UserError

READER = "mylab.readers:FolderReader"
SCENE = "scene0000"
ROOMS = 3  # pre-training rooms written in the layout: 2 train, 1 test


def write_folders(cfg, out: Path) -> list[str]:
    """The smoke data's first adaptation scene and first pre-training rooms, read by the
    synthetic reader of ``cfg``, written as ``<out>/<scene>/<sequence>/`` (the page's layout);
    returns the scenes."""
    reader = open_reader(cfg)
    scenes = [SCENE, *[s for s in reader.pool_scenes() if s not in cfg.data.scenes][:ROOMS]]
    for scene in scenes:
        for seq in reader.sequences(scene):
            d = out / scene / seq.name.rsplit("_", 1)[1]
            for sub in ("rgb", "depth", "labels"):
                (d / sub).mkdir(parents=True)
            rows = []
            for n in seq.frames:
                Image.fromarray(seq.color(n)).save(d / "rgb" / f"{n}.png")
                np.save(d / "depth" / f"{n}.npy", seq.depth(n))
                Image.fromarray(seq.label(n)).save(d / "labels" / f"{n}.png")
                pose = seq.pose(n)
                pose = np.full((4, 4), np.inf) if pose is None else pose
                rows.append(" ".join([n, *(repr(float(v)) for v in pose.ravel())]))
            (d / "poses.txt").write_text("\n".join(rows) + "\n")
            np.savetxt(d / "intrinsics_color.txt", seq.intrinsic_color)
            np.savetxt(d / "intrinsics_depth.txt", seq.intrinsic_depth)
    return scenes


@pytest.fixture(scope="module")
def folders(smoke_root, smoke_cache, tmp_path_factory):
    """``code``: the folder of the page's package ``mylab``; ``data``: the smoke data in its
    layout, the ``scenes`` there."""
    tmp = tmp_path_factory.mktemp("data-source")
    (tmp / "code").mkdir()
    package(tmp / "code", "readers", docs_block("extending/dataset.md", "docs-reader"))
    scenes = write_folders(smoke_config(smoke_root, smoke_cache, tmp), tmp / "folders")
    return SimpleNamespace(code=tmp / "code", data=tmp / "folders", scenes=scenes)


def read_as_folders(smoke_cfg, folders, tmp_path, *overrides):
    """The smoke config with the page's reader on the folders."""
    path = tmp_path / "smoke.yaml"
    save_config(smoke_cfg, path)
    return load_config(path, [f"data.source={READER}", f"data.root={folders.data}", *overrides])


@pytest.fixture
def mylab(folders, monkeypatch):
    """``mylab`` importable in this process, and forgotten afterwards (other tests make their
    own)."""
    monkeypatch.syspath_prepend(str(folders.code))
    yield
    for name in [m for m in sys.modules if m == "mylab" or m.startswith("mylab.")]:
        del sys.modules[name]


def test_the_pages_reader_gives_the_frames_the_synthetic_reader_gives(folders, smoke_cfg,
                                                                      tmp_path, mylab):
    size = tuple(smoke_cfg.data.image_size)
    frames = []
    for i, cfg in enumerate((read_as_folders(smoke_cfg, folders, tmp_path), smoke_cfg)):
        adapt, test = adaptation_split(cfg, SCENE)
        frames.append(load_frames(open_reader(cfg), adapt + test, size, tmp_path / str(i)))
    ours, theirs = frames
    assert [r.name for r in ours.refs] == [r.name for r in theirs.refs] and len(ours) > 20
    assert np.array_equal(ours.images, theirs.images)
    assert np.array_equal(ours.labels, theirs.labels) and ours.labels.any()
    assert np.array_equal(ours.poses, theirs.poses)


def test_the_benchmark_runs_on_a_reader_of_ones_own(folders, smoke_cfg, tmp_path, capfd,
                                                   store_template):
    empty_store(tmp_path / "runs", store_template)
    out = scenecl(capfd, "run", "--config", "smoke", "--run-name", "folders",
                  f"data.source={READER}", f"data.root={folders.data}",
                  f"data.cache_dir={tmp_path / 'cache'}", f"runs_dir={tmp_path / 'runs'}",
                  f"results_dir={tmp_path / 'results'}", f"data.scenes=[{SCENE}]",
                  "adapt.strategies=[finetune]", "adapt.rounds=1", "pretrain.epochs=2",
                  "pretrain.log_mlflow=false", cwd=tmp_path, import_from=(folders.code,))
    assert out.returncode == 0, out.stderr[-3000:]
    with (tmp_path / "results" / "folders" / "metrics.csv").open() as f:
        rows = list(csv.DictReader(f))
    adapted = [r for r in rows if r["strategy"] == "finetune" and r["kind"] == "pred"
               and r["stream"] == "test"]
    assert adapted and {r["scene"] for r in rows} == {SCENE}
    # the scene's adaptation and test frames are those of the synthetic data it was made from
    split = [str(len(refs)) for refs in adaptation_split(smoke_cfg, SCENE)]
    assert {(r["train_frames"], r["test_frames"]) for r in adapted} == {tuple(split)}
    # pre-trained on the other scenes of the folders
    (manifest,) = (tmp_path / "cache" / "splits").glob("*.json")
    pool = json.loads(manifest.read_text())
    assert sorted(pool["train_scenes"] + pool["test_scenes"]) == folders.scenes[1:]


@pytest.mark.no_store
@pytest.mark.parametrize("source, message", [
    ("nosuch.module:Reader", "data.source 'nosuch.module:Reader': cannot import module "
                             "'nosuch.module' (No module named 'nosuch'); install it or put its "
                             "folder on PYTHONPATH"),
    ("mylab.readers:Nope", "data.source 'mylab.readers:Nope': module 'mylab.readers' has no "
                           "attribute 'Nope'"),
    ("mylab.readers:read", "mylab.readers:read is not a class; name a SceneReader class"),
    ("mylab.readers:FolderSequence", "mylab.readers:FolderSequence is not a SceneReader: it has "
                                     "no prepare, pool_scenes, sequences, sequence, "
                                     "adaptation_only"),
    ("folders", "data.source: 'folders' is neither a built-in reader (synthetic, scannet) nor "
                "'package.module:Reader'"),
])  # fmt: skip
def test_a_source_that_is_no_reader_stops_the_run_before_any_work(smoke_cfg, tmp_path, capsys,
                                                                  mylab, source, message):
    cfg_path = tmp_path / "cfg.yaml"
    save_config(smoke_cfg, cfg_path)
    rc = main(["run", "--config", str(cfg_path), f"data.source={source}"])
    one_line_error(rc, capsys.readouterr().err, message)
    assert not (tmp_path / "runs").exists()


def test_a_reader_whose_sequences_are_no_rgbd_sequences_is_one_line(folders, smoke_cfg, tmp_path,
                                                                     mylab):
    (folders.code / "mylab" / "half.py").write_text(
        "from mylab.readers import FolderReader\n\n\n"
        "class Half(FolderReader):\n"
        "    def sequences(self, scene):\n"
        "        return [object()]\n")
    cfg = read_as_folders(smoke_cfg, folders, tmp_path, "data.source=mylab.half:Half")
    with pytest.raises(UserError) as e:
        adaptation_split(cfg, SCENE)
    assert str(e.value) == (
        f"data.source 'mylab.half:Half': a sequence of scene {SCENE} (object) is not an "
        "RGBDSequence: it has no id, name, frames, intrinsic_color, intrinsic_depth, color_size, "
        "has_labels, pose, color, depth, label, files, valid_frames, check_depth, issues_of, "
        "describe_issues (see docs/extending/dataset.md)")
