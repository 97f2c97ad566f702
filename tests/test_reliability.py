"""Nothing lost, nothing mixed, no tracebacks: runs under faults, as a careful user meets them.

Process and file-system faults are real: subprocesses that are killed or sent SIGTERM, a real
``mlflow server`` stopped by PID mid-run, an output path blocked by a folder in its place."""

import contextlib
import csv
import json
import os
import signal
import socket
import subprocess
import threading
import time
from pathlib import Path

import forked
import pytest
from in_process import scenecl
from servers import free_port, killed_on_exit, start_mlflow_server, stop

from scenecl.benchmark.cli import main
from scenecl.benchmark.config import save_config
from scenecl.benchmark.files import HOST
from scenecl.benchmark.runs.runner import run_lock

TIMEOUT = 600


def small(smoke_cfg):
    """Two jobs: the reference job and one round of fine-tuning on one scene."""
    cfg = smoke_cfg.model_copy(deep=True)
    cfg.data.scenes = ["scene0000"]
    cfg.adapt.strategies = ["finetune"]
    cfg.adapt.rounds = 1
    return cfg


def run_args(cfg_path, *args) -> list[str]:
    return ["run", "--config", str(cfg_path), *args]


def cli(cfg_path, *args) -> forked.Forked:
    """The run started in a process of its own, where the test kills it, stops it or starts
    two."""
    return forked.start(*run_args(cfg_path, *args))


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


def test_an_interrupted_force_never_mixes_two_configs(cfg_file, tmp_path, capfd):
    cfg, path = cfg_file
    assert scenecl(capfd, *run_args(path)).returncode == 0
    run_dir = Path(cfg.runs_dir) / "smoke"
    old_hash = records(run_dir)[0]["config_hash"]
    # --force with another config, killed after its first job
    proc = cli(path, "adapt.epochs=2", "--force")
    with killed_on_exit(proc):
        wait_for(lambda: any(r["config_hash"] != old_hash for r in records(run_dir)), proc,
                 "a job of the new config finished")
        proc.kill()
        out = proc.communicate(timeout=60)[0]
    assert "--force: moved the earlier" in out
    aside = [p for p in run_dir.parent.iterdir() if p.name.startswith("smoke.replaced-")]
    assert len(aside) == 1 and {r["config_hash"] for r in records(aside[0])} == {old_hash}
    # the same command without --force finishes the new config only
    done = scenecl(capfd, *run_args(path, "adapt.epochs=2"))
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
    proc = cli(path)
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
    from scenecl.benchmark.cli.entry import _interrupt
    from scenecl.benchmark.tracking.tracker import Tracker, default_tracking_uri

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


def test_losing_the_tracking_server_is_one_line_and_the_rerun_resumes(cfg_file, tmp_path,
                                                                     capfd):
    from mlflow.tracking import MlflowClient

    cfg, path = cfg_file
    store, port = tmp_path / "store", free_port()
    store.mkdir()
    uri = f"http://127.0.0.1:{port}"
    server = start_mlflow_server(store, port)
    try:
        run_dir = Path(cfg.runs_dir) / "smoke"
        # the run in this process; a thread stops the server once a job has finished
        done, stopped = threading.Event(), []

        def stop_the_server():
            deadline = time.time() + TIMEOUT
            while time.time() < deadline and not done.is_set():
                if list((run_dir / "jobs").glob("*.json")):
                    stop(server)
                    return stopped.append(True)
                time.sleep(0.2)

        stopper = threading.Thread(target=stop_the_server, daemon=True)
        stopper.start()
        try:
            run = scenecl(capfd, *run_args(path, "--tracking-uri", uri))
        finally:
            done.set()
            stopper.join(timeout=60)
        assert stopped == [True], "the run ended before a job finished"
        assert run.returncode == 2, run.stderr
        one_line_error(run.stderr, f"MLflow tracking at {uri}", "rerun the same command to resume")
        server = start_mlflow_server(store, port)
        assert scenecl(capfd, *run_args(path, "--tracking-uri", uri)).returncode == 0
        assert all(r["tracked"] for r in records(run_dir))
        client = MlflowClient(uri)
        exp = client.get_experiment_by_name("scenecl")
        runs = client.search_runs([exp.experiment_id])
        finished = {r.data.tags["scenecl.job"] for r in runs  # a job's, not its labellings'
                    if r.data.tags.get("scenecl.kind") == "job" and r.info.status == "FINISHED"
                    and "/" not in r.data.tags["scenecl.job"]}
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


# -- resource exhaustion, damaged stores, bounded waits, concurrent starts ---------------------
@contextlib.contextmanager
def small_disk(folder: Path, size: str):
    """A tmpfs of ``size`` at ``folder`` (a disk that fills); skips where mounting is refused."""
    folder.mkdir(parents=True, exist_ok=True)
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(folder)],
                           capture_output=True, text=True, timeout=30)
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here (needs root): {mount.stderr.strip()}")
    try:
        yield folder
    finally:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True, timeout=30)


def grow(folder: Path, size: str) -> None:
    """Free space on a :func:`small_disk`."""
    subprocess.run(["mount", "-o", f"remount,size={size}", str(folder)], check=True,
                   timeout=30)


def checkpoint_writer(path):
    from scenecl.benchmark.config import ModelConfig
    from scenecl.benchmark.models.checkpoint import save_checkpoint
    from scenecl.benchmark.models.registry import build_model

    model_cfg = ModelConfig()
    save_checkpoint(path, build_model(model_cfg), model_cfg, (64, 96))


def arrays_writer(path):
    import numpy as np

    from scenecl.benchmark.files import save_npz_atomic

    save_npz_atomic(path, compressed=False, a=np.ones(1 << 20))


def frames_writer(path):
    import numpy as np

    from scenecl.benchmark.data.cache import _decode_all

    with pytest.MonkeyPatch.context() as mp:  # decoded frames, written as a cache entry
        mp.setattr("scenecl.benchmark.data.cache._decode", lambda reader, ref, size: (
            np.ones((*size, 3), np.uint8), np.ones(size, np.uint8), np.eye(4)))
        mp.setattr("scenecl.benchmark.data.cache._issues",
                   lambda reader, refs, ok, desc: ({}, []))
        _decode_all(None, [None] * 40, (120, 160), path, "error", "frames")


@pytest.mark.parametrize("writer, name", [(checkpoint_writer, "model.pt"),
                                          (arrays_writer, "arrays.npz"),
                                          (frames_writer, "frames")])
def test_a_write_that_fills_the_disk_names_the_file(tmp_path, writer, name):
    from scenecl.benchmark.errors import DiskFullError

    with small_disk(tmp_path / "disk", "1m") as disk:
        target = disk / "out" / name
        with pytest.raises(DiskFullError) as e:
            writer(target)
        assert e.value.path == target and "the disk is full" in str(e.value)
        assert not target.exists() and not list(disk.rglob(".*.tmp*")), "a half-written file"


def test_a_full_disk_stops_the_run_in_one_line_and_the_rerun_resumes(cfg_file, tmp_path,
                                                                     capsys):
    """runs_dir on a disk with room for the job records but not for a network's weights."""
    cfg, path = cfg_file
    runs = tmp_path / "runs"
    store = f"sqlite:///{tmp_path / 'store' / 'mlflow.db'}"
    with small_disk(runs, "1m"):
        argv = ["run", "--config", str(path), f"runs_dir={runs}", f"tracking.uri={store}"]
        assert main(argv) == 2
        err = capsys.readouterr().err
        one_line_error(err, "the disk is full", "rerun the same command")
        assert "checkpoints/finetune__" in err, err
        assert not list(runs.rglob(".*.tmp*")), "a half-written file was left"
        assert [r["job"]["strategy"] for r in records(runs / "smoke")] == ["pretrained"]
        grow(runs, "64m")
        assert main(argv) == 0
        assert len(records(runs / "smoke")) == 2


def finished_jobs(db: Path) -> set[tuple[str, str]]:
    """(run name, job) of the finished job runs in the SQLite store ``db`` (read afresh: this
    process's MLflow keeps its connections to a store's file); not their labellings' runs
    (``<job>/pse:...``)."""
    import sqlite3

    with contextlib.closing(sqlite3.connect(db)) as con:
        return set(con.execute(
            "SELECT n.value, j.value FROM runs"
            " JOIN tags k ON k.run_uuid = runs.run_uuid AND k.key = 'scenecl.kind'"
            " JOIN tags j ON j.run_uuid = runs.run_uuid AND j.key = 'scenecl.job'"
            " JOIN tags n ON n.run_uuid = runs.run_uuid AND n.key = 'scenecl.run_name'"
            " WHERE k.value = 'job' AND runs.status = 'FINISHED'"
            " AND j.value NOT LIKE '%/%'"))


def test_a_damaged_store_is_one_line_and_a_fresh_one_gets_the_finished_jobs(cfg_file, capsys):
    cfg, path = cfg_file
    assert main(["run", "--config", str(path)]) == 0
    db = Path(cfg.runs_dir) / "mlflow.db"
    jobs = finished_jobs(db)
    db.write_bytes(db.read_bytes()[: db.stat().st_size // 3])  # truncated
    capsys.readouterr()
    assert main(["run", "--config", str(path)]) == 2
    one_line_error(capsys.readouterr().err, f"tracking store {db.resolve()} is damaged",
                   "move it aside", "--tracking-uri")
    db.rename(db.with_name("mlflow.db.old"))
    # in a process of its own: this one's MLflow keeps a connection to the old file
    rerun = cli(path)
    with killed_on_exit(rerun):
        out, err = rerun.communicate(timeout=TIMEOUT)
    assert rerun.returncode == 0, err
    assert "finished earlier" in out  # nothing redone
    assert finished_jobs(db) == jobs and len(jobs) == 2  # logged again from the records


def foreign_store(db: Path) -> None:
    import sqlite3

    with contextlib.closing(sqlite3.connect(db)) as con:
        con.execute("CREATE TABLE photos (id INTEGER)")
        con.commit()


def newer_store(db: Path) -> None:
    import sqlite3

    from scenecl.benchmark.tracking.tracker import Tracker

    Tracker(f"sqlite:///{db}", "made")
    with contextlib.closing(sqlite3.connect(db)) as con:
        con.execute("UPDATE alembic_version SET version_num = 'ffffffffffff'")
        con.commit()


@pytest.mark.parametrize("make, expected", [
    (foreign_store, "is another program's database, not an MLflow store (its tables: photos)"),
    (newer_store, "was made by a newer MLflow (schema ffffffffffff"),
    (lambda db: db.write_text("not a database at all" * 100), "is damaged or not a database"),
])  # fmt: skip
def test_a_store_of_another_kind_is_refused_before_any_work(cfg_file, tmp_path, capsys, make,
                                                            expected):
    cfg, path = cfg_file
    db = tmp_path / "other" / "mlflow.db"
    db.parent.mkdir()
    make(db)
    before = db.read_bytes()
    assert main(["run", "--config", str(path), "--tracking-uri", f"sqlite:///{db}"]) == 2
    one_line_error(capsys.readouterr().err, f"tracking store {db} {expected}", "move it aside")
    assert db.read_bytes() == before  # left as it was
    assert not list((Path(cfg.runs_dir) / "smoke" / "jobs").glob("*.json"))


def test_a_ray_address_where_nothing_listens_is_one_line_within_the_bound(cfg_file, capsys):
    pytest.importorskip("ray")
    cfg, path = cfg_file
    address = f"127.0.0.1:{free_port()}"
    start = time.monotonic()
    assert main(["run", "--config", str(path), "--executor", "ray", "--ray-address", address,
                 "executor.wait_timeout_s=5"]) == 2
    assert time.monotonic() - start < 30
    one_line_error(capsys.readouterr().err, f"cannot reach the Ray cluster at {address}",
                   "ray start --head")


def test_a_lock_held_elsewhere_is_answered_naming_its_holder(tmp_path, caplog):
    import threading

    from scenecl.benchmark.files import file_lock

    entry = tmp_path / "entry"
    got = threading.Event()

    def wait_for_it():
        with file_lock(entry, notice_s=0.5):
            got.set()

    with file_lock(entry):
        waiter = threading.Thread(target=wait_for_it)
        waiter.start()
        deadline = time.monotonic() + 20
        while "waiting for" not in caplog.text and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not got.is_set()
    waiter.join(timeout=20)
    assert got.is_set()
    assert f"{entry}.lock: PID {os.getpid()} on {HOST} holds it" in caplog.text


def test_runs_started_together_on_a_fresh_folder_all_finish_alike(cfg_file, tmp_path):
    """Two runs of different names at the same instant: one store, one fresh cache (the store's
    tables, the pre-trained network and every cache entry made once), the same numbers."""
    cfg, path = cfg_file
    fresh = tmp_path / "fresh"
    overrides = [f"runs_dir={fresh / 'runs'}", f"results_dir={fresh / 'results'}",
                 f"data.cache_dir={fresh / 'cache'}",
                 "pretrain.epochs=2"]  # the network is made once, however well it learns
    procs = [cli(path, "--run-name", name, *overrides) for name in ("a", "b")]
    for proc in procs:
        with killed_on_exit(proc):
            err = proc.communicate(timeout=TIMEOUT)[1]
        assert proc.returncode == 0, err
    a, b = ([{k: v for k, v in r.items() if k != "run"} for r in
             read_rows(fresh / "results" / name / "metrics.csv")] for name in ("a", "b"))
    assert a == b and len(a) > 0
    jobs = finished_jobs(fresh / "runs" / "mlflow.db")
    assert {run for run, _ in jobs} == {"a", "b"} and len(jobs) == 4  # each run's two jobs
