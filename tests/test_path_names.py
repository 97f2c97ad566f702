"""Names that become paths (run, experiment, scene and strategy names) are refused with one
line before any work when they could leave their folder: separators, ``..``, absolute paths,
empty names. Nothing is written anywhere, in the configured folders or beside them."""

import shutil
from pathlib import Path

import pytest

from scenecl.benchmark.cli import main
from scenecl.benchmark.path_names import NAME_RULE

RESULTS = Path(__file__).resolve().parents[1] / "results"
UNSAFE = ["../escape", "/tmp/scenecl-absolute", "a/b", "..", ".", "", ".hidden", "x" * 101]


def tree(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def one_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.mark.parametrize("name", UNSAFE)
@pytest.mark.parametrize("key, override", [
    ("--run-name", "--run-name={}"),
    ("name", "name='{}'"),
    ("tracking.experiment", "tracking.experiment='{}'"),
    ("data.scenes", "data.scenes=[scene0000, '{}']"),
    ("data.pretrain_scenes", "data.pretrain_scenes=['{}']"),
])  # fmt: skip
def test_unsafe_names_are_refused_before_any_work(key, override, name, tmp_path, monkeypatch,
                                                  capsys):
    monkeypatch.chdir(tmp_path)  # relative paths land here, and are seen
    folders = [f"runs_dir={tmp_path / 'out' / 'runs'}",
               f"results_dir={tmp_path / 'out' / 'results'}", f"data.root={tmp_path / 'data'}"]
    # a tracking server that does not answer: were the name let through, the run stops there
    assert main(["run", "--config", "smoke", *folders, override.format(name),
                 "--tracking-uri", "http://127.0.0.1:9"]) == 2
    line = one_line(capsys.readouterr().err)
    assert key in line and NAME_RULE in line, line
    assert tree(tmp_path) == []
    assert not Path("/tmp/scenecl-absolute").exists()


def test_a_report_of_a_run_outside_the_results_folder_is_refused(tmp_path, capsys):
    """``--run ../outside`` would read ``<results-dir>/../outside`` and write its report there."""
    outside = tmp_path / "outside"
    outside.mkdir()
    for f in ("metrics.csv", "config.yaml"):  # a finished run's
        shutil.copy(RESULTS / "synthetic" / f, outside)
    before = tree(tmp_path)
    assert main(["report", "--run", "../outside", "--results-dir", str(tmp_path / "results")]) == 2
    line = one_line(capsys.readouterr().err)
    assert "--run '../outside'" in line and NAME_RULE in line
    assert tree(tmp_path) == before
