"""``mapping.backend``: the built-in TSDF behind the ``LabelMapper`` protocol, and the one-line
errors for a name that does not resolve, before any work."""

import pytest
from test_bad_data import cli, make_scene, one_line_error

from scenecl.benchmark.config import MappingConfig, load_config
from scenecl.mapping.backend import HasClassEvidence, HasMesh, LabelMapper, mapper_class

NEAREST = "mylab.mapping:NearestFrame"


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
