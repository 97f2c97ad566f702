"""Shared fixtures: the smoke dataset is generated once per test session, and caches (decoded
frames, pre-trained weights, pseudo-labels: all keyed by content) are shared between tests."""

import pytest

from scenecl.benchmark.config import load_config


@pytest.fixture(scope="session")
def smoke_root(tmp_path_factory):
    """A generated smoke dataset (configs/smoke.yaml) in ScanNet's layout."""
    from scenecl.benchmark.data.synthetic.generate import generate_dataset

    root = tmp_path_factory.mktemp("smoke") / "data"
    generate_dataset(load_config("configs/smoke.yaml").synthetic, root)
    return root


@pytest.fixture(scope="session")
def smoke_cache(tmp_path_factory):
    return tmp_path_factory.mktemp("smoke-cache")


@pytest.fixture
def smoke_cfg(smoke_root, smoke_cache, tmp_path):
    """The smoke config on the shared dataset and caches, with per-test outputs."""
    return load_config(
        "configs/smoke.yaml",
        [
            f"data.root={smoke_root}",
            f"data.cache_dir={smoke_cache}",
            f"runs_dir={tmp_path / 'runs'}",
            f"results_dir={tmp_path / 'results'}",
        ],
    )
