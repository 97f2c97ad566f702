"""Shared fixtures: the smoke dataset is generated once per test session, and caches (decoded
frames, pre-trained weights, pseudo-labels: all keyed by content) are shared between tests, as
is one run of the whole smoke grid that several tests read.

Under pytest-xdist (``make test`` runs ``-n auto``) the workers share them too: the caches lock
each entry while it is built, as jobs on a cluster do. Each worker then gets its share of the
cores as torch threads (``SCENECL_THREADS``, inherited by the runs the tests start)."""

import os
import subprocess
import sys
from pathlib import Path

# before torch loads (as `scenecl` sets it): spinning OpenMP threads collapse on shared cores
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import pytest  # noqa: E402
from stores import TEMPLATE, empty_store  # noqa: E402

from scenecl.benchmark.config import load_config  # noqa: E402
from scenecl.benchmark.files import file_lock  # noqa: E402

WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if WORKERS > 1:
    import torch

    os.environ.setdefault("SCENECL_THREADS",
                          str(max(1, len(os.sched_getaffinity(0)) // WORKERS)))
    torch.set_num_threads(int(os.environ["SCENECL_THREADS"]))


def shared_dir(tmp_path_factory, name: str):
    """``name`` under the session's temp folder, the same for every xdist worker."""
    base = tmp_path_factory.getbasetemp()
    if "PYTEST_XDIST_WORKER" in os.environ:
        base = base.parent  # <pytest-N>/popen-gwK -> <pytest-N>
    path = base / name
    path.mkdir(exist_ok=True)
    return path


@pytest.fixture(scope="session")
def smoke_root(tmp_path_factory):
    """A generated smoke dataset (configs/smoke.yaml) in ScanNet's layout."""
    from scenecl.benchmark.data.synthetic.generate import generate_dataset

    root = shared_dir(tmp_path_factory, "smoke") / "data"
    with file_lock(root):  # one worker generates, the others wait (and find it complete)
        generate_dataset(load_config("configs/smoke.yaml").synthetic, root, progress=False)
    return root


@pytest.fixture(scope="session")
def smoke_cache(tmp_path_factory):
    return shared_dir(tmp_path_factory, "smoke-cache")


@pytest.fixture(scope="session")
def store_template(smoke_cache):
    """Where :func:`empty_store` keeps the session's store to copy."""
    return Path(smoke_cache).parent / TEMPLATE


# the slowest files first, so that xdist's workers (one file at a time, ``--dist loadfile``)
# finish together; the others follow in their usual order. The second's first test makes the
# shared smoke grid while the first file, which needs none, runs beside it.
SLOW_FIRST = ("test_reliability.py", "test_process_executor.py", "test_process_faults.py",
              "test_ray_executor.py", "test_online.py", "test_scannet_end_to_end.py",
              "test_runner.py", "test_packaging.py", "test_data_source.py", "test_docs.py")


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.path.name
        return SLOW_FIRST.index(name) if name in SLOW_FIRST else len(SLOW_FIRST)
    items.sort(key=rank)  # stable: tests keep their order within a file


def smoke_config(root, cache, out, *overrides, store: bool = True):
    """The smoke config on the shared dataset and caches, with its outputs under ``out``; its
    runs folder starts with an empty tracking store (:func:`empty_store`) unless not ``store``."""
    cfg = load_config("configs/smoke.yaml", [f"data.root={root}", f"data.cache_dir={cache}",
                                             f"runs_dir={out / 'runs'}",
                                             f"results_dir={out / 'results'}", *overrides])
    if store:
        empty_store(Path(cfg.runs_dir), Path(cache).parent / TEMPLATE)
    return cfg


# one fusion of a tiny frame: numba compiles the map's kernels and caches them (cache=True, in
# mapping/__pycache__), which costs ~20-30 s of CPU in each process that finds no cache yet
COMPILE_MAPPING = """
import numpy as np
from scenecl.mapping import SemanticVolume
K = np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]])
SemanticVolume(voxel_size=0.05).integrate(np.full((48, 64), 1.0, np.float32), K, np.eye(4),
                                          np.ones((48, 64), np.uint8), K)
"""
_compiling: list[subprocess.Popen] = []


def pytest_configure(config):
    config.addinivalue_line("markers", "no_store: the smoke config's runs folder starts absent "
                            "(the test checks that a refused run writes nothing)")
    if config.getoption("numprocesses", None) and not hasattr(config, "workerinput"):
        # xdist's controller: in a fresh clone the map's kernels are compiled once, while the
        # workers start and make the smoke data and network, rather than by every worker that
        # maps at once (a run without -n, of a file or two, is not held up by it)
        _compiling.append(subprocess.Popen([sys.executable, "-c", COMPILE_MAPPING],
                                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))


def pytest_unconfigure(config):
    for proc in _compiling:
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)


@pytest.fixture
def smoke_cfg(smoke_root, smoke_cache, tmp_path, request):
    """The smoke config with per-test outputs."""
    store = request.node.get_closest_marker("no_store") is None
    return smoke_config(smoke_root, smoke_cache, tmp_path, store=store)


@pytest.fixture(scope="session")
def smoke_grid(smoke_root, smoke_cache, tmp_path_factory):
    """The whole smoke grid, run once per session with one thread per job (as the Ray
    executor's workers): its config and ``metrics.csv``. Tests read it and do not change it."""
    from scenecl.benchmark.runs.runner import Runner
    from scenecl.benchmark.tracking.tracker import default_tracking_uri

    out = shared_dir(tmp_path_factory, "smoke-grid")
    cfg = smoke_config(smoke_root, smoke_cache, out)
    metrics = Path(cfg.results_dir) / "smoke" / "metrics.csv"
    with file_lock(out), pytest.MonkeyPatch.context() as mp:
        if not metrics.is_file():
            import torch

            threads = torch.get_num_threads()
            mp.setenv("SCENECL_THREADS", "1")
            try:
                Runner(cfg, "smoke", default_tracking_uri(cfg.runs_dir)).run()
            finally:
                torch.set_num_threads(threads)
    return cfg, metrics


@pytest.fixture(scope="session")
def smoke_online(smoke_root, smoke_cache, tmp_path_factory):
    """The smoke preset's online protocol (``protocol=online``: every online strategy on both
    scenes), run once per session: its config and ``metrics.csv``. Tests do not change it."""
    from scenecl.benchmark.runs.runner import Runner
    from scenecl.benchmark.tracking.tracker import default_tracking_uri

    out = shared_dir(tmp_path_factory, "smoke-online")
    cfg = smoke_config(smoke_root, smoke_cache, out, "protocol=online")
    metrics = Path(cfg.results_dir) / "smoke" / "metrics.csv"
    with file_lock(out):
        if not metrics.is_file():
            Runner(cfg, "smoke", default_tracking_uri(cfg.runs_dir)).run()
    return cfg, metrics

