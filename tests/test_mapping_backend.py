"""``mapping.backend``: the built-in TSDF and a backend of one's own through the ``LabelMapper``
protocol, and the one-line errors for a name that does not resolve, before any work."""

import sys

import numpy as np
import pytest
from test_bad_data import cli, make_scene, one_line_error
from test_docs import docs_block, package

from scenecl.benchmark.config import MappingConfig, load_config
from scenecl.mapping.backend import HasClassEvidence, HasMesh, LabelMapper, mapper_class

NEAREST = "mylab.mapping:NearestFrame"


@pytest.fixture
def nearest_frame(tmp_path, monkeypatch):
    """The docs' nearest-frame backend, importable as :data:`NEAREST`."""
    package(tmp_path, "mapping", docs_block("extending/mapping.md", "docs-mapper"))
    monkeypatch.syspath_prepend(str(tmp_path))
    yield NEAREST
    # other tests make a package mylab of their own, in other folders
    for name in [m for m in sys.modules if m == "mylab" or m.startswith("mylab.")]:
        del sys.modules[name]


def test_the_tsdf_is_the_default_and_a_label_mapper_with_evidence_and_mesh():
    from scenecl.mapping.tsdf import TsdfMapper

    assert mapper_class(MappingConfig().backend) is TsdfMapper
    mapper = TsdfMapper(MappingConfig(device="cpu"))
    assert isinstance(mapper, LabelMapper)
    assert isinstance(mapper, HasClassEvidence) and isinstance(mapper, HasMesh)


def test_the_default_backend_leaves_config_hashes_and_cache_keys_as_they_were():
    # the built-in is left out of the dump: runs and caches made before the key existed resume
    assert "backend" not in load_config("smoke").mapping.model_dump()
    cfg = load_config("smoke", [f"mapping.backend={NEAREST}"])
    assert cfg.mapping.model_dump()["backend"] == NEAREST
    assert cfg.hash() != load_config("smoke").hash()


def test_label_scene_maps_with_the_named_backend(smoke_cfg, nearest_frame):
    """The run's labelling stage: the nearest-frame map gives each adaptation frame its own
    labels, the TSDF does not, and the two are cached apart."""
    from scenecl.benchmark.data.frames import FrameStore
    from scenecl.benchmark.pipeline.labelling import GROUND_TRUTH_SOURCE, cache_key, label_scene

    frames = FrameStore(smoke_cfg).scene("scene0000")
    cache = f"{smoke_cfg.data.cache_dir}/pseudo"
    nearest_cfg = load_config("smoke", [f"mapping.backend={nearest_frame}"]).mapping
    size = frames.adapt.images.shape[1:3]
    assert cache_key(frames, GROUND_TRUTH_SOURCE, nearest_cfg, size) != \
        cache_key(frames, GROUND_TRUTH_SOURCE, smoke_cfg.mapping, size)
    tsdf = label_scene(frames, None, smoke_cfg.mapping, cache, GROUND_TRUTH_SOURCE)
    nearest = label_scene(frames, None, nearest_cfg, cache, GROUND_TRUTH_SOURCE)
    np.testing.assert_array_equal(nearest.adapt, frames.adapt.labels)
    assert not np.array_equal(tsdf.adapt, frames.adapt.labels)
    assert not np.array_equal(nearest.test, tsdf.test)
    assert nearest.scores["adapt"]["accuracy"] == 1.0
    # no class evidence: the map's diagnostics are empty, not made up
    assert nearest.summary["voxels"] == 0 and len(nearest.voxel_confidence) == 0
    assert nearest.diagnostics["map"] == {"majority_share": None, "multi_view_share": None}
    assert tsdf.summary["voxels"] > 0 and tsdf.diagnostics["map"]["majority_share"] > 0.5


def test_a_run_maps_with_the_named_backend(smoke_cfg, nearest_frame, tmp_path, capsys):
    """The reference jobs and the report of a run on a backend without class evidence: GT-Pse
    is each adaptation frame's ground truth, 1-Pse its prediction, and no consistency figure."""
    import pandas as pd

    from scenecl.benchmark.config import save_config

    save_config(smoke_cfg, tmp_path / "cfg.yaml")
    rc, _, err = cli(capsys, "run", "--config", tmp_path / "cfg.yaml", "adapt.strategies=[]",
                     f"mapping.backend={nearest_frame}")
    assert rc == 0, err[-3000:]
    results = tmp_path / "results" / "smoke"
    rows = pd.read_csv(results / "metrics.csv").query("stream == 'adapt'")
    by = rows.set_index(["scene", "strategy", "kind"])["accuracy"]
    for scene in smoke_cfg.data.scenes:
        assert by[scene, "ground_truth", "pse"] == 1.0
        assert by[scene, "pretrained", "pse"] == by[scene, "pretrained", "pred"]
    assert not list(results.rglob("consistency_*"))


BAD = [
    ("nosuch.module:Backend", ["cannot import module 'nosuch.module'"]),
    ("json:NoSuchClass", ["module 'json' has no attribute 'NoSuchClass'"]),
    ("json:dumps", ["dumps is not a class", "integrate, finish, render, memory_bytes"]),
    ("json:JSONDecoder", ["JSONDecoder is not a LabelMapper: it lacks integrate, finish, "
                          "render, memory_bytes"]),
    ("tsdff", ["unknown backend; use tsdf", "package.module:Class"]),
]


@pytest.mark.parametrize("backend,needles", BAD)
def test_a_backend_that_does_not_resolve_stops_the_run_before_any_work(tmp_path, capsys,
                                                                       backend, needles):
    rc, _, err = cli(capsys, "run", "--config", "smoke", f"mapping.backend={backend}",
                     f"runs_dir={tmp_path / 'runs'}", f"results_dir={tmp_path / 'results'}",
                     f"data.root={tmp_path / 'data'}")
    one_line_error(rc, err, f"mapping.backend {backend!r}", *needles)
    assert not any(tmp_path.iterdir())  # no data generated, no run folder, no MLflow store


def test_a_backend_that_does_not_resolve_stops_pseudo_label_before_any_work(tmp_path, capsys):
    scene = make_scene(tmp_path / "data")
    rc, _, err = cli(capsys, "pseudo-label", "--scene", scene, "--labels", "gt",
                     "--out", tmp_path / "out", "mapping.backend=nosuch.module:Backend")
    one_line_error(rc, err, "mapping.backend 'nosuch.module:Backend'", "'nosuch.module'")
    assert not (tmp_path / "out").exists()
