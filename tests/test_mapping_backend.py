"""``mapping.backend``: the built-in TSDF behind the ``LabelMapper`` protocol."""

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
