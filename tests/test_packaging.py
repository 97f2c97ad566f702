"""The built wheel, installed into a fresh venv outside the repository, and the CLI's options.

The wheel is built from a copy of the source tree: an in-tree build writes ``build/`` into the
working tree, and a stale ``build/lib`` would ship modules that no longer exist. The fresh venv
sees the main venv's dependencies through a ``.pth`` path line (no torch download); path lines
do not run the other ``.pth`` files there, so the main venv's editable ``scenecl`` stays out.
"""

from __future__ import annotations

import csv
import io
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from stores import empty_store

from scenecl import __version__
from scenecl.benchmark.cli import main
from scenecl.benchmark.cli.entry import build_parser
from scenecl.benchmark.config import load_config, preset_names
from scenecl.benchmark.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
PRESETS = ["scannet", "smoke", "synthetic", "synthetic-full"]
# outputs and caches at the top of a working tree (results/ stays: it must not be shipped)
TOP_LEVEL_OUTPUTS = shutil.ignore_patterns(
    ".git", ".venv", "build", "dist", "*.egg-info", ".cache", ".pytest_cache", ".ruff_cache",
    "runs", "data", "mlruns", "mlflow.db",
)  # fmt: skip


def _not_sources(folder: str, names: list[str]) -> set[str]:
    top = TOP_LEVEL_OUTPUTS(folder, names) if Path(folder) == REPO else set()
    return top | {n for n in names if n == "__pycache__"}
PY = f"python{sys.version_info.major}.{sys.version_info.minor}"


def _run(cmd, timeout, **kw) -> subprocess.CompletedProcess:
    # a clean environment: nothing may reach the repository through PYTHONPATH or user site
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PYTHONNOUSERSITE"] = "1"
    p = subprocess.run(
        [str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, env=env, **kw
    )
    tail = f"{p.stdout[-3000:]}\n{p.stderr[-3000:]}"
    assert p.returncode == 0, f"{cmd} exited {p.returncode}:\n{tail}"
    return p


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Path:
    """A copy of the source tree (other edits to the working tree do not race the build)."""
    src = tmp_path_factory.mktemp("src") / "scenecl"
    shutil.copytree(REPO, src, ignore=_not_sources)
    return src


@pytest.fixture(scope="module")
def wheel(src, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index",
          "-q", "-w", out, "."], timeout=300, cwd=src)  # fmt: skip
    (whl,) = out.glob("scenecl-*.whl")
    return whl


@pytest.fixture(scope="module")
def venv(wheel, tmp_path_factory) -> Path:
    """A fresh venv with only the wheel installed; dependencies come from the main venv."""
    env = tmp_path_factory.mktemp("venv") / "env"
    _run([sys.executable, "-m", "venv", "--without-pip", env], timeout=120)
    python = env / "bin" / "python"
    # before the .pth exists: pip must not see the main venv's scenecl
    _run([sys.executable, "-m", "pip", "--python", python, "install", "-q", "--no-deps",
          "--no-index", "--no-cache-dir", wheel], timeout=300)  # fmt: skip
    site = env / "lib" / PY / "site-packages"
    (site / "_scenecl_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    return env


def test_wheel_ships_one_package_the_presets_and_the_license(wheel, src):
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        dist_info = next(n.split("/")[0] for n in names if n.split("/")[0].endswith(".dist-info"))
        assert z.read(f"{dist_info}/top_level.txt").decode().split() == ["scenecl"]
        record = [row[0] for row in csv.reader(io.StringIO(z.read(f"{dist_info}/RECORD").decode()))]
        entry_points = z.read(f"{dist_info}/entry_points.txt").decode()
    assert sorted(record) == sorted(names)
    assert {n.split("/")[0] for n in names} == {"scenecl", dist_info}
    for p in PRESETS:
        assert f"scenecl/configs/{p}.yaml" in names
    assert any(n.startswith(f"{dist_info}/") and n.endswith("/LICENSE") for n in names)
    for n in names:
        folders = n.split("/")[:-1]
        assert "tests" not in folders and "results" not in folders, n
    assert "scenecl = scenecl.benchmark.cli:main" in entry_points
    # every module of the sub-packages: setup.cfg lists packages one by one
    modules = [f.relative_to(src).as_posix() for top in ("benchmark", "strategies", "mapping")
               for f in (src / top).rglob("*.py")]  # fmt: skip
    assert "benchmark/cli/entry.py" in modules
    assert [m for m in modules if f"scenecl/{m}" not in names] == []


def test_installed_package_imports_from_the_fresh_venv(venv, tmp_path):
    code = (
        "import sys, scenecl, scenecl.benchmark, scenecl.strategies, scenecl.mapping\n"
        "assert not [m for m in sys.modules if 'editable' in m], 'editable finder leaked in'\n"
        "print(scenecl.__file__)\n"
        "print(scenecl.__version__)\n"
    )
    out = _run([venv / "bin" / "python", "-c", code], timeout=120, cwd=tmp_path).stdout.split()
    assert Path(out[0]).resolve().is_relative_to(venv.resolve())
    assert not Path(out[0]).resolve().is_relative_to(REPO)
    assert out[1] == __version__


def test_installed_command_prints_its_version(venv, tmp_path):
    out = _run([venv / "bin" / "scenecl", "--version"], timeout=120, cwd=tmp_path).stdout
    assert out.strip() == f"scenecl {__version__}"


def test_installed_command_runs_the_smoke_preset(venv, tmp_path, smoke_root, smoke_cache,
                                                store_template):
    # the run's outputs in tmp_path; one scene, strategy and round to be quick, on the session's
    # smoke data and caches (the network pre-trained for one scene, as other tests use it)
    overrides = [
        f"data.root={smoke_root}",
        f"data.cache_dir={smoke_cache}",
        f"runs_dir={tmp_path / 'runs'}",
        f"results_dir={tmp_path / 'results'}",
        "adapt.strategies=[finetune]",
        "adapt.rounds=1",
        "data.scenes=[scene0000]",
    ]
    empty_store(tmp_path / "runs", store_template)
    _run([venv / "bin" / "scenecl", "run", "--config", "smoke", *overrides], timeout=600,
         cwd=tmp_path)  # fmt: skip
    assert (tmp_path / "results" / "smoke" / "metrics.csv").is_file()


def test_version_flag(capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["--version"])
    assert e.value.code == 0
    assert capsys.readouterr().out.strip() == f"scenecl {__version__}"


@pytest.mark.parametrize(
    "argv, verbose",
    [
        (["-v", "run", "--config", "smoke"], True),
        (["run", "--config", "smoke", "-v"], True),
        (["run", "--verbose", "--config", "smoke"], True),
        (["run", "--config", "smoke"], False),
        (["--verbose", "report", "--run", "x"], True),
        (["bench", "mapping"], False),
    ],
)
def test_verbose_before_or_after_the_subcommand(argv, verbose):
    assert build_parser().parse_args(argv).verbose is verbose


def test_presets_by_name_are_the_shipped_files():
    assert preset_names() == PRESETS
    for p in PRESETS:
        assert load_config(p) == load_config(REPO / "configs" / f"{p}.yaml")


def test_a_file_is_preferred_over_a_preset_name(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("smoke").write_text("name: mine\n")
    assert load_config("smoke").name == "mine"


def test_unknown_config_name_lists_the_presets(capsys):
    with pytest.raises(ConfigError, match="smok.*scannet, smoke, synthetic"):
        load_config("smok")
    assert main(["generate", "--config", "smok"]) == 2
    err = capsys.readouterr().err
    assert "'smok'" in err and "smoke" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_local_results_are_ignored_and_the_reference_folders_are_not():
    if not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    committed = sorted({Path(f).parts[1] for f in subprocess.run(
        ["git", "-C", str(REPO), "ls-files", "results/*/*"], capture_output=True, text=True,
        check=True).stdout.splitlines()})
    paths = ["results/smoke/metrics.csv", "results/my-run/table.md", "results/README.md",
             *(f"results/{c}/metrics.csv" for c in committed)]
    ignored = subprocess.run(["git", "-C", str(REPO), "check-ignore", "--no-index", *paths],
                             capture_output=True, text=True).stdout.split()
    assert committed and ignored == ["results/smoke/metrics.csv", "results/my-run/table.md"]
