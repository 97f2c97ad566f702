"""A config's relative paths resolve against the project home (``SCENECL_HOME``, else the
checkout), not the current folder; the config's hash and the keys of cached work do not
depend on where the home is."""

import json
from pathlib import Path

from scenecl.benchmark.cli import main
from scenecl.benchmark.config import load_config
from scenecl.benchmark.data.cache import fingerprint
from scenecl.benchmark.data.reader import open_reader
from scenecl.benchmark.data.splits import (
    FrameRef,
    _checksum,
    adaptation_split,
    manifest_path,
    pretrain_split,
)
from scenecl.benchmark.home import project_home, project_path
from scenecl.benchmark.models.pretrained import pretrain_key

REPO = Path(__file__).resolve().parents[1]

# config.hash() and pretrain_key() of the presets before paths resolved against the home: job
# records and cached pre-trainings are found by them
PRESET_KEYS = {
    "synthetic": ("e6fad451bd1b", "25b7faf20970"),
    "smoke": ("303874f762c4", "364008179963"),
    "scannet": ("e314bda06a85", "42c5c827c208"),
}


def home_with_smoke_data(home: Path, smoke_root: Path, smoke_cache: Path) -> None:
    """The smoke preset's relative data and cache folders under ``home``, linked to the
    session's smoke data and caches."""
    (home / ".cache").mkdir(parents=True)
    (home / ".cache" / "smoke-data").symlink_to(smoke_root)
    (home / ".cache" / "scenecl").symlink_to(smoke_cache)


def test_the_home_is_scenecl_home_else_the_checkout(tmp_path, monkeypatch):
    monkeypatch.delenv("SCENECL_HOME", raising=False)
    assert project_home() == REPO  # an editable checkout: where `make run` has always written
    monkeypatch.setenv("SCENECL_HOME", str(tmp_path))
    monkeypatch.chdir(REPO)
    assert project_home() == tmp_path
    assert project_path("runs") == tmp_path / "runs"
    assert project_path("/abs/data") == Path("/abs/data")


def test_the_presets_hash_as_before_wherever_the_home_is(tmp_path, monkeypatch):
    monkeypatch.setenv("SCENECL_HOME", str(tmp_path / "home"))
    monkeypatch.chdir(tmp_path)
    for name, (config_hash, network_key) in PRESET_KEYS.items():
        cfg = load_config(name)
        assert (cfg.hash(), pretrain_key(cfg)) == (config_hash, network_key), name
    # the committed reference results were made with this config
    provenance = json.loads((REPO / "results" / "synthetic" / "provenance.json").read_text())
    assert provenance["config_hash"] == PRESET_KEYS["synthetic"][0]


def test_caches_made_from_the_checkout_are_found_again(smoke_root, tmp_path, monkeypatch):
    """Frame, pseudo-label and score caches are keyed by the frames' paths: those that were
    relative to the current folder (the checkout) keep their keys, and a split manifest that
    lists relative paths names frames under the home."""
    home = tmp_path / "home"
    (home / "data").mkdir(parents=True)
    (home / "data" / "smoke").symlink_to(smoke_root)
    monkeypatch.setenv("SCENECL_HOME", str(home))
    monkeypatch.chdir(tmp_path)
    cfg = load_config("smoke", ["data.root=data/smoke", f"data.cache_dir={tmp_path / 'cache'}"])
    adapt, test = adaptation_split(cfg, "scene0000")
    assert all(Path(r.scene_dir).is_relative_to(home / "data" / "smoke") for r in adapt)
    as_before = [FrameRef(str(Path(r.scene_dir).relative_to(home)), r.name) for r in adapt]
    reader = open_reader(cfg)
    key = fingerprint(reader, adapt, (64, 96))
    monkeypatch.chdir(home)  # where those relative paths were read from
    assert fingerprint(reader, as_before, (64, 96)) == key
    monkeypatch.chdir(tmp_path)

    # a manifest as written when paths resolved against the current folder
    train, held_out = pretrain_split(cfg)
    path = manifest_path(cfg)
    m = json.loads(path.read_text())
    for part in ("train", "test"):
        m[part] = [[str(Path(d).relative_to(home)), n] for d, n in m[part]]
    m["checksum"] = _checksum(m["train"], m["test"])
    path.write_text(json.dumps(m))
    assert pretrain_split(cfg) == (train, held_out)


def test_a_run_from_another_folder_writes_under_scenecl_home(smoke_root, smoke_cache, tmp_path,
                                                             monkeypatch, capsys):
    home, elsewhere = tmp_path / "home", tmp_path / "elsewhere"
    home_with_smoke_data(home, smoke_root, smoke_cache)
    elsewhere.mkdir()
    monkeypatch.setenv("SCENECL_HOME", str(home))
    monkeypatch.chdir(elsewhere)
    grid = ["adapt.strategies=[finetune]", "adapt.rounds=1", "data.scenes=[scene0000]"]
    assert main(["run", "--config", "smoke", *grid]) == 0
    out = capsys.readouterr().out
    assert f"project home: {home} " in out
    assert f"runs: {home / 'runs' / 'smoke'}, results: {home / 'results' / 'smoke'}" in out
    assert list(elsewhere.iterdir()) == []  # no ./.cache, ./runs, ./results, mlflow.db
    assert (home / "runs" / "mlflow.db").is_file() and (home / "runs" / "smoke" / "jobs").is_dir()
    assert (home / "results" / "smoke" / "metrics.csv").is_file()
    assert sorted(p.name for p in home.iterdir()) == [".cache", "results", "runs"]
    # the report reads the run where `scenecl run` wrote it
    assert main(["report", "--run", "smoke"]) == 0
    assert list(elsewhere.iterdir()) == []
