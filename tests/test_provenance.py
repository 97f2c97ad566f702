"""Provenance of a run's results, and `scenecl report --check` against the code's history (in a
git repository of the test's own)."""

from __future__ import annotations

import json
import os
import platform
import re
import signal
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

from scenecl.benchmark.cli import main
from scenecl.benchmark.config import load_config
from scenecl.benchmark.models.checkpoint import model_from_checkpoint, save_checkpoint, weights_hash
from scenecl.benchmark.models.pretrained import pretrain_dir
from scenecl.benchmark.models.registry import build_model
from scenecl.benchmark.report.sources import RunData
from scenecl.benchmark.report.writer import _provenance
from scenecl.benchmark.tracking import code_version, provenance


def git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True,
                          check=True).stdout.strip()


def commit(repo: Path, message: str, files: dict[str, str]) -> str:
    """Write ``files`` (path → text) and commit them; returns the commit."""
    for name, text in files.items():
        path = repo / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)
    git(repo, "add", "-A")
    git(repo, "commit", "-q", "-m", message)
    return git(repo, "rev-parse", "HEAD")


def record(repo: Path, folder: Path, code_hash: bool = False) -> dict:
    """A provenance record of the code as ``repo`` has it now, written into ``folder``; without
    ``code_hash`` one that predates the recorded hash."""
    sha, changed = code_version.code_state(repo)
    prov = {"written": "2026-01-01T00:00:00Z",
            "git": {"commit": sha, "dirty": bool(changed), "dirty_files": changed},
            "jobs": {"run": 3, "total": 3}, "versions": {"python": "3.11.7", "torch": "2.3.1"},
            "config_hash": "c0ffee123456",
            "pretrained": [{"seed": 0, "checkpoint": "cache/pretrain/k/model.pt",
                            "weights_hash": "feed0123456789ab"}],
            "machine": {"cpu": "Some CPU", "logical_cpus": 2, "torch_threads": 2,
                        "device": "cpu", "gpu": None, "os": "Linux"}}  # fmt: skip
    if code_hash:
        prov["versions"]["python"] = platform.python_version()  # the AST's
        prov["code_hash"] = code_version.code_hash(code_version.package_sources(repo))
    (folder / provenance.FILE).write_text(json.dumps(prov))
    return prov


@pytest.fixture
def repo(tmp_path):
    """A repository with code, a doc and a run's results, and the run's provenance."""
    repo = tmp_path / "repo"
    repo.mkdir()
    git(repo, "init", "-q")
    git(repo, "config", "user.email", "t@example.com")
    git(repo, "config", "user.name", "t")
    commit(repo, "first", {"code.py": "x = 1\n", "README.md": "# r\n",
                           "results/r/metrics.csv": "a\n1\n"})
    record(repo, repo / "results" / "r")
    return repo


def check(capsys, folder: Path) -> tuple[int, str, str]:
    rc = main(["report", "--check", str(folder)])
    out, err = capsys.readouterr()
    return rc, out, err


def test_results_of_the_current_commit(repo, capsys):
    rc, out, _ = check(capsys, repo / "results" / "r")
    assert rc == 0
    assert out.startswith(f"{repo / 'results' / 'r'}: made by the current commit "
                          f"{git(repo, 'rev-parse', 'HEAD')}\n")
    for shown in ("c0ffee123456", "feed0123456789ab", "Some CPU", "torch 2.3.1", "clean tree"):
        assert shown in out


def test_output_into_a_closed_pipe_ends_quietly(repo, capsys, monkeypatch):
    """`scenecl report --check F | head -1`: once ``head`` has left, a write fails with EPIPE.
    The command ends as SIGPIPE would end it, with nothing on stderr: no traceback, and no
    advice about writable folders (an EPIPE is an OSError too)."""
    read, write = os.pipe()
    os.close(read)  # the reader has left before the first line
    with os.fdopen(write, "w", buffering=1) as closed:
        monkeypatch.setattr(sys, "stdout", closed)
        rc = main(["report", "--check", str(repo / "results" / "r")])
        monkeypatch.undo()
    assert rc == 128 + signal.SIGPIPE
    assert capsys.readouterr().err == ""


def test_commits_to_results_and_docs_keep_the_code(repo, capsys):
    commit(repo, "new numbers", {"results/r/metrics.csv": "a\n2\n"})
    commit(repo, "docs", {"README.md": "# r, explained\n", "docs/notes.md": "more\n"})
    rc, out, _ = check(capsys, repo / "results" / "r")
    assert rc == 0 and "change only results/ and *.md docs" in out


def test_a_commit_to_the_code_is_listed(repo, capsys):
    commit(repo, "docs", {"README.md": "# r, explained\n"})
    sha = commit(repo, "faster code", {"code.py": "x = 2\n", "README.md": "# again\n"})
    rc, out, _ = check(capsys, repo / "results" / "r")
    assert rc == 1
    assert "1 commit(s) since change the code" in out
    assert f"  {sha[:7]} faster code\n      code.py\n" in out
    assert "README.md" not in out.split("recorded in")[0]  # only the code files it touches


def test_results_of_uncommitted_changes(repo, capsys):
    (repo / "code.py").write_text("x = 3\n")
    (repo / "results" / "r" / "metrics.csv").write_text("a\n3\n")  # the run's output: not code
    prov = record(repo, repo / "results" / "r")
    assert prov["git"]["dirty_files"] == ["code.py"]
    rc, out, _ = check(capsys, repo / "results" / "r")
    assert rc == 1 and "made from uncommitted changes" in out
    assert "commit: " + prov["git"]["commit"] + " (uncommitted changes to code.py)" in out


def test_the_code_hash_ignores_comments_docstrings_and_formatting():
    code = b'"""A module."""\n\ndef f(x):\n    """Twice x."""\n    return 2 * x  # doubled\n'
    same = b'def f(x):\n    # the double\n\n    return 2*x\n'
    base = {"__init__.py": b"", "m.py": code, "configs/a.yaml": b"lr: 0.1  # the default\n"}
    h = code_version.code_hash(base)
    assert code_version.code_hash({**base, "m.py": same}) == h
    assert code_version.code_hash({**base, "configs/a.yaml": b"{lr: 0.1}\n"}) == h
    assert code_version.code_hash({**base, "tests/test_m.py": b"x = 1\n", "notes.md": b"#"}) == h
    assert code_version.code_hash({**base, "m.py": code.replace(b"2 *", b"3 *")}) != h
    assert code_version.code_hash({**base, "configs/a.yaml": b"lr: 0.2\n"}) != h
    assert code_version.code_hash({**base, "sub/__init__.py": b"", "sub/n.py": b"y = 1\n"}) != h
    # a folder that is not a sub-package (no __init__.py) is not the package's code
    assert code_version.code_hash({**base, "scripts/n.py": b"y = 1\n"}) == h


def comment_only(repo: Path) -> None:
    (repo / "code.py").write_text("# the answer\nx = (\n    1\n)\n")


def test_a_commit_that_only_changes_comments_keeps_the_results_current(repo, capsys):
    """Against the recorded code hash, and for a record older than the hash, against that of
    its commit's files."""
    folder = repo / "results" / "r"
    for recorded in (False, True):
        record(repo, folder, code_hash=recorded)
        comment_only(repo)
        sha = commit(repo, "comments", {})
        rc, out, _ = check(capsys, folder)
        assert rc == 0, out
        assert "1 commit(s) since touch the code, none changes its AST" in out
        assert out.split("\n")[0].endswith(f"the same code as the current commit {sha}")
        commit(repo, "code", {"code.py": "x = 2\n"})
        rc, out, _ = check(capsys, folder)
        assert rc == 1 and "2 commit(s) since change the code" in out
        commit(repo, "back", {"code.py": "x = 1\n"})


def test_uncommitted_comments_keep_the_results_current(repo, capsys):
    folder = repo / "results" / "r"
    comment_only(repo)
    prov = record(repo, folder, code_hash=True)
    assert prov["git"]["dirty"]
    rc, out, _ = check(capsys, folder)
    assert rc == 0 and "uncommitted changes (to the files listed below) whose code has the " \
        "current commit's AST" in out
    (repo / "code.py").write_text("x = 3\n")
    record(repo, folder, code_hash=True)
    rc, out, _ = check(capsys, folder)
    assert rc == 1 and "not from a commit" in out


def test_a_sweep_is_checked_setting_by_setting(repo, capsys):
    sweep = repo / "results" / "sweep"
    for setting in ("shift-a", "shift-b"):
        (sweep / setting).mkdir(parents=True)
        record(repo, sweep / setting)
    (sweep / "sweep.csv").write_text("setting\n")
    rc, out, _ = check(capsys, sweep)
    assert rc == 0
    assert f"{sweep / 'shift-a'}: made by the current commit" in out
    assert f"{sweep / 'shift-b'}: made by the current commit" in out
    assert out.endswith(f"{sweep}: 2 settings, all made by the current code\n")
    commit(repo, "code", {"code.py": "x = 2\n"})
    record(repo, sweep / "shift-b")
    rc, out, _ = check(capsys, sweep)
    assert rc == 1 and out.endswith(f"{sweep}: 2 settings, 1 may be stale (shift-a)\n")


def one_line(err: str) -> str:
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


def test_what_cannot_be_checked_is_one_line(repo, tmp_path, capsys):
    folder = repo / "results" / "r"
    path = folder / provenance.FILE
    prov = json.loads(path.read_text())
    path.unlink()
    rc, _, err = check(capsys, folder)
    assert rc == 2 and str(path) in one_line(err) and "--force" in err
    path.write_text(json.dumps({**prov, "git": {**prov["git"], "commit": "ab" * 20}}))
    rc, _, err = check(capsys, folder)  # e.g. a shallow clone
    assert rc == 2 and "ab" * 20 in one_line(err) and "--unshallow" in err
    path.write_text(json.dumps({**prov, "jobs": {"run": 0, "total": 3}}))
    rc, _, err = check(capsys, folder)  # a rerun of finished jobs wrote it: the code is unknown
    assert rc == 2 and "none of the run's jobs" in one_line(err)
    path.write_text("{")
    rc, _, err = check(capsys, folder)
    assert rc == 2 and str(path) in one_line(err)
    outside = tmp_path / "elsewhere"
    outside.mkdir()
    (outside / provenance.FILE).write_text(json.dumps(prov))
    rc, _, err = check(capsys, outside)  # compared with the package's own checkout
    assert rc == 2 and str(code_version.PACKAGE_ROOT) in one_line(err)


def test_collect_and_render(tmp_path):
    cfg = load_config("smoke", [f"data.cache_dir={tmp_path / 'cache'}", "device=cpu"])
    prov = provenance.collect(cfg, jobs=(2, 5))
    assert set(prov) == {"written", "git", "code_hash", "jobs", "versions", "config_hash",
                         "pretrained", "machine", "executor", "seconds"}
    assert prov["code_hash"] == code_version.code_hash(
        code_version.commit_sources(code_version.PACKAGE_ROOT, "HEAD")) or prov["git"]["dirty"]
    sha, dirty = code_version.git_commit()  # the same state as the MLflow runs' tags
    assert prov["git"]["commit"] == sha and re.fullmatch(r"[0-9a-f]{40}", sha)
    assert prov["git"]["dirty"] is dirty and len(prov["git"]["dirty_files"]) <= provenance.LISTED
    assert not any(f.startswith("results/") for f in prov["git"]["dirty_files"])
    assert prov["jobs"] == {"run": 2, "total": 5} and prov["config_hash"] == cfg.hash()
    assert {"python", "torch", "avalanche-lib", "numpy", "scenecl"} <= set(prov["versions"])
    assert prov["versions"]["torch"] and prov["versions"]["scenecl"]
    m = prov["machine"]
    assert m["cpu"] and m["logical_cpus"] >= 1 and m["torch_threads"] >= 1
    assert m["device"] == "cpu" and m["gpu"] is None and m["os"]
    assert prov["executor"] == {"kind": "local", "nodes": [m]}  # the jobs ran here
    (net,) = prov["pretrained"]  # smoke: one seed
    assert net["seed"] == 0 and net["weights_hash"] is None  # not pre-trained yet
    json.dumps(prov)  # plain data

    model = build_model(cfg.model)
    path = save_checkpoint(pretrain_dir(cfg) / "model.pt", model, cfg.model, cfg.data.image_size)
    prov = provenance.collect(cfg)
    (net,) = prov["pretrained"]
    assert net["checkpoint"] == str(path)
    # the hash that names the network's pseudo-labels
    assert net["weights_hash"] == weights_hash(model_from_checkpoint(path)[0])

    folder = tmp_path / "results" / "run"
    written = provenance.write_provenance(cfg, folder, (1, 1))
    assert json.loads(written.read_text())["jobs"] == {"run": 1, "total": 1}
    provenance.write_provenance(cfg, folder, (0, 1))  # a rerun of finished jobs keeps it
    assert json.loads(written.read_text())["jobs"] == {"run": 1, "total": 1}

    run = RunData(name="run", metrics=pd.DataFrame(), source=str(folder / "metrics.csv"))
    md = provenance.to_markdown(_provenance(run), "Provenance, run run")
    assert md.startswith("## Provenance, run run\n\n- commit: `")
    for shown in (sha, cfg.hash(), net["weights_hash"], "logical CPUs", "torch "):
        assert shown in md
    assert "(seed 0)" not in md  # one network: no seed to tell apart


def test_each_seed_has_its_own_pretrained_network(tmp_path):
    """``pretrain.per_seed``: seed s pre-trains with ``pretrain.seed + s`` (seed 0 keeps the
    single-seed network); without it, or with a given checkpoint, every seed shares one."""
    from scenecl.benchmark.models.pretrained import network_seeds, pretrain_key, pretrained_path

    over = [f"data.cache_dir={tmp_path / 'cache'}", "device=cpu", "seeds=[0,1,2]"]
    cfg = load_config("smoke", over)
    one = load_config("smoke", [f"data.cache_dir={tmp_path / 'cache'}", "device=cpu"])
    assert network_seeds(cfg) == [0, 1, 2]
    paths = [pretrained_path(cfg, s) for s in cfg.seeds]
    assert len(set(paths)) == 3 and paths[0] == pretrained_path(one)
    seed1 = load_config("smoke", [*over, "pretrain.seed=1"])
    assert paths[1] == pretrained_path(seed1)  # the same network as pre-training with seed 1
    shared = load_config("smoke", [*over, "pretrain.per_seed=false"])
    assert pretrain_key(shared) == pretrain_key(cfg)
    assert network_seeds(shared) == [0]
    assert {pretrained_path(shared, s) for s in cfg.seeds} == {paths[0]}
    from scenecl.benchmark.runs.runner import Runner

    runner = Runner(cfg, "seeds", "sqlite:///unused.db")
    for job in runner.jobs:  # every job (references included) starts from its seed's network
        if job.is_reference or job.round == 1:
            assert runner.inputs(job).start == paths[job.seed]
        assert runner.inputs(job).pretrained == paths[job.seed]
    given = load_config("smoke", [*over, f"model.pretrained_checkpoint={tmp_path / 'net.pt'}"])
    assert network_seeds(given) == [0] and pretrained_path(given, 2) == tmp_path / "net.pt"

    model = build_model(cfg.model)
    for s in (0, 2):
        save_checkpoint(paths[s], model, cfg.model, cfg.data.image_size)
    nets = provenance.collect(cfg)["pretrained"]
    assert [n["seed"] for n in nets] == [0, 1, 2]
    assert [n["weights_hash"] is None for n in nets] == [False, True, False]
    lines = provenance._networks({"pretrained": nets})
    assert len(lines) == 3 and "(seed 1)" in lines[1] and str(paths[1]) in lines[1]


def test_a_run_says_where_its_jobs_ran(tmp_path):
    cfg = load_config("smoke", [f"data.cache_dir={tmp_path / 'cache'}", "device=cpu",
                                "executor.kind=ray"])
    node = {"cpu": "Xeon", "logical_cpus": 8, "torch_threads": 1, "device": "cuda",
            "gpu": "H100", "os": "Linux"}
    prov = provenance.collect(cfg, jobs=(3, 3), nodes=[node, node])
    assert provenance.summary(prov)[-2] == ("jobs ran on: ray, Xeon, 8 logical CPUs, 1 torch "
                                            "threads, device cuda (H100) × 2")
    prov["executor"]["kind"] = "local"
    prov["executor"]["nodes"] = [prov["machine"]]  # one job after another in this process
    assert not any(line.startswith("jobs ran") for line in provenance.summary(prov))
    # local worker processes run at their own threads, not at the driver's
    prov["executor"]["nodes"] = [{**prov["machine"], "torch_threads": 1, "workers": 2}]
    assert provenance.summary(prov)[-2] == ("jobs ran in 2 local worker processes of 1 torch "
                                            "thread(s) each")


def test_a_run_records_the_wall_time_of_its_stages(smoke_grid):
    """The grid's run timed what it did: the data, pre-training (or their caches) and the
    jobs, in its provenance and its Markdown."""
    cfg, metrics = smoke_grid
    prov = json.loads((metrics.parent / "provenance.json").read_text())
    assert list(prov["seconds"]) == ["data", "pre-training", "jobs"]
    assert prov["seconds"]["jobs"] > 0 and all(v >= 0 for v in prov["seconds"].values())
    (line,) = [x for x in provenance.summary(prov) if x.startswith("wall time")]
    assert line.startswith("wall time of the stages this process ran: data ")
    assert "jobs " in line and "; in all " in line
    assert provenance.stage_times({"jobs": 59.4, "report": 119.7}) == \
        "jobs 59.4 s, report 2 min 0 s; in all 2 min 59 s"
