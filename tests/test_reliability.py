"""Nothing lost, nothing mixed, no tracebacks: runs under faults, as a careful user meets them.

Process and file-system faults are real: subprocesses that are killed or sent SIGTERM, a real
``mlflow server`` stopped by PID mid-run, an output path blocked by a folder in its place."""

import csv
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from servers import free_port, killed_on_exit, start_mlflow_server, stop

from scenecl.benchmark.cli import main
from scenecl.benchmark.config import save_config
from scenecl.benchmark.files import HOST
from scenecl.benchmark.runner import run_lock

TIMEOUT = 600


def small(smoke_cfg):
    """Two jobs: the reference job and one round of fine-tuning on one scene."""
    cfg = smoke_cfg.model_copy(deep=True)
    cfg.data.scenes = ["scene0000"]
    cfg.adapt.strategies = ["finetune"]
    cfg.adapt.rounds = 1
    return cfg


def cli(cfg_path, *args):
    return [sys.executable, "-m", "scenecl.benchmark.cli", "run", "--config", str(cfg_path),
            *args]  # fmt: skip


def wait_for(predicate, proc, what, timeout=TIMEOUT):
    deadline = time.time() + timeout
    while not predicate():
        assert proc.poll() is None, f"the run ended before {what}"
        assert time.time() < deadline, f"timed out waiting for {what}"
        time.sleep(0.2)


def records(run_dir: Path) -> list[dict]:
    found = []
    for p in sorted((run_dir / "jobs").glob("*.json")):
        try:
            found.append(json.loads(p.read_text()))
        except (OSError, json.JSONDecodeError):  # moved or replaced while we read
            pass
    return found


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def one_line_error(err: str, *expected: str) -> None:
    lines = [line for line in err.strip().splitlines() if "error" in line]
    assert len(lines) == 1, err
    assert "Traceback" not in err, err
    for text in expected:
        assert text in lines[0], (text, lines[0])


@pytest.fixture
def cfg_file(smoke_cfg, tmp_path):
    cfg = small(smoke_cfg)
    path = tmp_path / "cfg.yaml"
    save_config(cfg, path)
    return cfg, path


def test_an_interrupted_force_never_mixes_two_configs(cfg_file, tmp_path):
    cfg, path = cfg_file
    assert subprocess.run(cli(path), timeout=TIMEOUT).returncode == 0
    run_dir = Path(cfg.runs_dir) / "smoke"
    old_hash = records(run_dir)[0]["config_hash"]
    # --force with another config, killed after its first job
    proc = subprocess.Popen(cli(path, "adapt.epochs=2", "--force"), stdout=subprocess.PIPE,
                            text=True)
    with killed_on_exit(proc):
        wait_for(lambda: any(r["config_hash"] != old_hash for r in records(run_dir)), proc,
                 "a job of the new config finished")
        proc.kill()
        out = proc.communicate(timeout=60)[0]
    assert "--force: moved the earlier" in out
    aside = [p for p in run_dir.parent.iterdir() if p.name.startswith("smoke.replaced-")]
    assert len(aside) == 1 and {r["config_hash"] for r in records(aside[0])} == {old_hash}
    # the same command without --force finishes the new config only
    done = subprocess.run(cli(path, "adapt.epochs=2"), timeout=TIMEOUT)
    assert done.returncode == 0
    hashes = {r["config_hash"] for r in records(run_dir)}
    assert len(hashes) == 1 and old_hash not in hashes
    rows = read_rows(Path(cfg.results_dir) / "smoke" / "metrics.csv")
    assert len(rows) == sum(len(r["rows"]) for r in records(run_dir))


def test_the_end_of_a_run_is_finished_by_the_rerun(cfg_file, capsys):
    from mlflow.tracking import MlflowClient

    cfg, path = cfg_file
    blocked = Path(cfg.results_dir) / "smoke" / "metrics.csv"
    blocked.mkdir(parents=True)  # a folder where metrics.csv goes: writing it fails
    assert main(["run", "--config", str(path)]) == 2
    one_line_error(capsys.readouterr().err, str(blocked))
    assert not list(blocked.parent.glob(".*.tmp*")), "an orphan temp file was left"
    blocked.rmdir()
    assert main(["run", "--config", str(path)]) == 0
    assert "finished earlier" in capsys.readouterr().out
    client = MlflowClient(f"sqlite:///{Path(cfg.runs_dir).resolve() / 'mlflow.db'}")
    exp = client.get_experiment_by_name("scenecl")
    (parent,) = client.search_runs([exp.experiment_id], "tags.`scenecl.kind` = 'parent'")
    assert parent.info.status == "FINISHED"
    assert "metrics.csv" in {a.path for a in client.list_artifacts(parent.info.run_id)}


def test_a_second_run_of_the_same_name_is_refused(cfg_file, capsys):
    cfg, path = cfg_file
    with run_lock(Path(cfg.runs_dir) / ".smoke.lock", "smoke"):
        assert main(["run", "--config", str(path)]) == 2
    one_line_error(capsys.readouterr().err, "run 'smoke' is in progress",
                   f"PID {os.getpid()} on {socket.gethostname()}")
    assert not (Path(cfg.runs_dir) / "smoke" / "jobs").exists()


def test_sigterm_stops_cleanly_and_marks_the_runs_killed(cfg_file):
    from mlflow.tracking import MlflowClient

    cfg, path = cfg_file
    run_dir = Path(cfg.runs_dir) / "smoke"
    proc = subprocess.Popen(cli(path), stderr=subprocess.PIPE, text=True)
    with killed_on_exit(proc):
        wait_for(lambda: len(list((run_dir / "jobs").glob("*.json"))) >= 1, proc,
                 "a job finished")
        proc.send_signal(signal.SIGTERM)
        err = proc.communicate(timeout=120)[1]
    assert proc.returncode == 130, err
    assert "interrupted; rerun the same command to resume" in err and "Traceback" not in err
    client = MlflowClient(f"sqlite:///{Path(cfg.runs_dir).resolve() / 'mlflow.db'}")
    exp = client.get_experiment_by_name("scenecl")
    runs = client.search_runs([exp.experiment_id])
    assert runs and "RUNNING" not in {r.info.status for r in runs}
    parent = [r for r in runs if r.data.tags.get("scenecl.kind") == "parent"]
    assert [r.info.status for r in parent] == ["KILLED"]


def test_a_stop_inside_a_tracking_call_comes_when_the_call_returns(tmp_path, monkeypatch):
    """SIGTERM while the store's client works (SQLAlchemy's pool catches ``BaseException``
    there, logs a traceback and, from a finalizer, goes on) is held until the call returns,
    then stops the run as always: the run it was creating exists."""
    from scenecl.benchmark.cli import _interrupt
    from scenecl.benchmark.tracking import Tracker, default_tracking_uri

    tracker = Tracker(default_tracking_uri(tmp_path), "held")
    create_run = tracker.client.create_run

    def interrupted_create_run(*args, **kwargs):
        os.kill(os.getpid(), signal.SIGTERM)
        time.sleep(0.1)  # the handler would raise here, were the signal not held
        return create_run(*args, **kwargs)

    monkeypatch.setattr(tracker.client, "create_run", interrupted_create_run)
    previous = signal.signal(signal.SIGTERM, _interrupt)
    try:
        with pytest.raises(KeyboardInterrupt):
            tracker.start_run("job", {})
    finally:
        signal.signal(signal.SIGTERM, previous)
    names = {r.info.run_name for r in tracker._search("attributes.status = 'RUNNING'")}
    assert names == {"held", "job"}  # the parent, and the job's run: created, then stopped


def test_losing_the_tracking_server_is_one_line_and_the_rerun_resumes(cfg_file, tmp_path):
    from mlflow.tracking import MlflowClient

    cfg, path = cfg_file
    store, port = tmp_path / "store", free_port()
    store.mkdir()
    uri = f"http://127.0.0.1:{port}"
    server = start_mlflow_server(store, port)
    try:
        run_dir = Path(cfg.runs_dir) / "smoke"
        proc = subprocess.Popen(cli(path, "--tracking-uri", uri), stderr=subprocess.PIPE,
                                text=True)
        with killed_on_exit(proc):
            wait_for(lambda: len(list((run_dir / "jobs").glob("*.json"))) >= 1, proc,
                     "a job finished")
            stop(server)
            err = proc.communicate(timeout=300)[1]
        assert proc.returncode == 2, err
        one_line_error(err, f"MLflow tracking at {uri}", "rerun the same command to resume")
        server = start_mlflow_server(store, port)
        assert subprocess.run(cli(path, "--tracking-uri", uri), timeout=TIMEOUT).returncode == 0
        assert all(r["tracked"] for r in records(run_dir))
        client = MlflowClient(uri)
        exp = client.get_experiment_by_name("scenecl")
        runs = client.search_runs([exp.experiment_id])
        finished = {r.data.tags["scenecl.job"] for r in runs
                    if r.data.tags.get("scenecl.kind") == "job" and r.info.status == "FINISHED"}
        assert finished == {r["job"]["strategy"].replace(":", "-") + "__" + r["job"]["scene"]
                            + f"__r{r['job']['round']}__s{r['job']['seed']}"
                            for r in records(run_dir)}
    finally:
        stop(server)


def test_damaged_records_and_checkpoints_are_redone(cfg_file, capsys):
    cfg, path = cfg_file
    assert main(["run", "--config", str(path)]) == 0
    run_dir = Path(cfg.runs_dir) / "smoke"
    metrics = Path(cfg.results_dir) / "smoke" / "metrics.csv"
    before = metrics.read_bytes()
    record = next((run_dir / "jobs").glob("pretrained__*.json"))
    record.write_text('{"job": ')  # torn
    (ckpt,) = (run_dir / "checkpoints").glob("finetune__*.pt")
    ckpt.write_bytes(ckpt.read_bytes()[:1000])  # truncated
    stale = run_dir / f".metrics.{HOST}-99999999.tmp.csv"
    stale.write_text("left by a killed process")
    capsys.readouterr()
    assert main(["run", "--config", str(path)]) == 0
    assert not stale.exists()
    assert metrics.read_bytes() == before  # the redone jobs measured the same, to the bit


@pytest.mark.parametrize("argv, expected", [
    (["data.scenes=[scene0000,", "scene0001]"], "quote the whole override"),
    (["seeds=[]"], "seeds"),
    (["data.scenes=[]"], "data.scenes"),
    (["--tracking-uri", "ftp://example/x"], "unknown scheme 'ftp'"),
    (["data.scenes=[scene0000, scene0042]"], "scene0042"),
])  # fmt: skip
def test_bad_arguments_fail_before_any_work(cfg_file, capsys, argv, expected):
    cfg, path = cfg_file
    assert main(["run", "--config", str(path), *argv]) == 2
    err = capsys.readouterr().err
    assert expected in err and "Traceback" not in err
    assert not list((Path(cfg.runs_dir) / "smoke" / "jobs").glob("*.json"))  # no job ran


def test_unwritable_locations_are_one_line(smoke_cfg, tmp_path, capsys):
    cfg = small(smoke_cfg)
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where a folder should be")
    for key in ("runs_dir", "results_dir"):
        path = tmp_path / f"{key}.yaml"
        save_config(cfg.model_copy(update={key: str(blocker / "x")}), path)
        assert main(["run", "--config", str(path)]) == 2
        one_line_error(capsys.readouterr().err, str(blocker))
    store = f"sqlite:///{blocker}/mlflow.db"
    save_config(cfg, tmp_path / "ok.yaml")
    assert main(["run", "--config", str(tmp_path / "ok.yaml"), "--tracking-uri", store]) == 2
    one_line_error(capsys.readouterr().err, "is a file, not a folder")
