"""The local executor with two worker processes (``executor.workers: 2``, one thread per job) on
the smoke grid's fine-tuning jobs, against the whole grid run one job at a time: the same
``metrics.csv`` lines to the byte; a job that raises (the run going on, or stopping in one
line as the one of a job run in the driver does, and its traceback in a file); a sequence of
jobs kept in order. Workers are real processes, forked by a fork server (test_process_faults.py
kills them)."""

import json
import os
from pathlib import Path

import pytest

from scenecl.benchmark.cli import main
from scenecl.benchmark.config import save_config
from scenecl.benchmark.files import HOST

JOBS = ("smoke,independent,pretrained__", "smoke,independent,finetune__")


def finetune_grid(smoke_cfg, tmp_path: Path, strategies=("finetune",), **executor) -> Path:
    """The smoke grid's reference and fine-tuning jobs, run by two workers; the config file."""
    cfg = smoke_cfg.model_copy(update={
        "adapt": smoke_cfg.adapt.model_copy(update={"strategies": list(strategies)}),
        "executor": smoke_cfg.executor.model_copy(update={"workers": 2, **executor})})
    path = tmp_path / "cfg.yaml"
    save_config(cfg, path)
    return path


def metrics_lines(tmp_path: Path) -> list[str]:
    return (tmp_path / "results" / "smoke" / "metrics.csv").read_text().splitlines()


def the_grids_lines(smoke_grid) -> list[str]:
    """The lines of the one-job-at-a-time grid's ``metrics.csv`` that the fine-tuning run has."""
    header, *rows = smoke_grid[1].read_text().splitlines()
    return [header, *(r for r in rows if r.startswith(JOBS))]


def children_of(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def is_fork_server(pid: int) -> bool:
    try:
        return b"multiprocessing.forkserver" in Path(f"/proc/{pid}/cmdline").read_bytes()
    except OSError:
        return False


def workers_of(pid: int) -> list[int]:
    """The running pool workers of process ``pid``: the children of its fork server."""
    return [w for server in children_of(pid) if is_fork_server(server)
            for w in children_of(server)]


def test_two_workers_give_the_lines_of_one_job_at_a_time(smoke_cfg, tmp_path, smoke_grid):
    from mlflow.tracking import MlflowClient

    assert main(["run", "--config", str(finetune_grid(smoke_cfg, tmp_path))]) == 0
    assert metrics_lines(tmp_path) == the_grids_lines(smoke_grid)
    prov = json.loads((tmp_path / "results" / "smoke" / "provenance.json").read_text())
    assert [(n["workers"], n["torch_threads"]) for n in prov["executor"]["nodes"]] == [(2, 1)]

    client = MlflowClient(f"sqlite:///{(tmp_path / 'runs' / 'mlflow.db').resolve()}")
    exp = client.get_experiment_by_name("scenecl")
    runs = client.search_runs([exp.experiment_id], "tags.`scenecl.kind` = 'job'")
    records = (tmp_path / "runs" / "smoke" / "jobs").glob("*.json")
    assert {r.data.tags["scenecl.job"] for r in runs} >= {p.stem for p in records}
    assert {r.info.status for r in runs} == {"FINISHED"}
    # the workers logged each job's training curve into the run the driver started
    finetune = next(r for r in runs if r.data.tags["scenecl.job"].startswith("finetune__")
                    and "/" not in r.data.tags["scenecl.job"])  # not its labelling's run
    assert "Loss_Epoch/train_phase/train_stream" in finetune.data.metrics


def test_a_job_that_raises_in_a_worker_fails_its_run_and_the_others_go_on(smoke_cfg, tmp_path,
                                                                          capsys):
    from mlflow.tracking import MlflowClient
    from testlab.failing import MESSAGE

    path = finetune_grid(smoke_cfg, tmp_path, ["testlab.failing:make_failing"],
                         on_error="continue")
    assert main(["run", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "job(s) did not finish" in err and MESSAGE in err and "Traceback" not in err
    jobs = tmp_path / "runs" / "smoke" / "jobs"
    assert sorted(p.stem.split("__")[0] for p in jobs.glob("*.json")) == ["pretrained"] * 2
    client = MlflowClient(f"sqlite:///{(tmp_path / 'runs' / 'mlflow.db').resolve()}")
    exp = client.get_experiment_by_name("scenecl")
    runs = client.search_runs([exp.experiment_id], "tags.`scenecl.job` LIKE 'testlab%'")
    # round 1 of each scene ran and failed; round 2 starts from it and never ran
    assert len(runs) == 2 and {r.info.status for r in runs} == {"FAILED"}
    assert all(MESSAGE in r.data.tags["scenecl.error"] and r.data.tags["scenecl.node"]
               for r in runs)


@pytest.mark.parametrize("workers", [1, 2], ids=["in-process", "worker-processes"])
def test_a_job_that_raises_is_one_line_and_its_traceback_a_file(smoke_cfg, tmp_path, capsys,
                                                                workers):
    """The same line whether the job ran in this process or in a worker: the job, the error,
    the file with its traceback; ``-v`` shows the traceback too."""
    from testlab.failing import MESSAGE

    one_scene = smoke_cfg.model_copy(update={
        "data": smoke_cfg.data.model_copy(update={"scenes": ["scene0000"]})})
    path = finetune_grid(one_scene, tmp_path, ["testlab.failing:make_failing"], workers=workers)
    job = "testlab.failing-make_failing__scene0000__r1__s0"
    log = tmp_path / "runs" / "smoke" / "jobs" / f"{job}.log"
    assert main(["run", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == (
        f"scenecl run: error: job {job} failed on {HOST}: RuntimeError: {MESSAGE} (traceback: "
        f"{log}); the jobs that finished are kept: fix the cause and rerun the same command")
    trace = log.read_text()
    assert trace.startswith("Traceback (most recent call last)") and MESSAGE in trace
    assert "in make_failing" in trace  # the user's own function, where it raised

    assert main(["-v", "run", "--config", str(path)]) == 2  # the same job, raising again
    assert "in make_failing" in capsys.readouterr().err


def test_a_sequence_of_jobs_runs_in_order_and_as_one_job_at_a_time(smoke_cfg, tmp_path):
    """The sequential protocol is one chain per strategy (scene k's round 1 starts from scene
    k−1's last round): two workers keep its order, and give the one-at-a-time numbers."""
    lines = {}
    for workers in (1, 2):
        out = tmp_path / f"workers{workers}"
        out.mkdir()
        cfg = smoke_cfg.model_copy(update={
            "protocol": "sequential", "runs_dir": str(out / "runs"),
            "results_dir": str(out / "results"),  # one round: the chain is across scenes
            "adapt": smoke_cfg.adapt.model_copy(update={"rounds": 1})})
        path = finetune_grid(cfg, out, workers=workers)
        assert main(["run", "--config", str(path)]) == 0
        lines[workers] = metrics_lines(out)
    assert lines[1] == lines[2]


def test_the_default_workers_fit_the_cores_and_the_memory(smoke_cfg, monkeypatch):
    import psutil

    from scenecl.benchmark.executors.local import local_workers

    cfg = smoke_cfg.model_copy(update={"device": "cpu", "executor": smoke_cfg.executor.model_copy(
        update={"workers": None, "memory_per_job_gb": 3.0})})
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(8)))
    for available_gib, workers in ((100, 8), (10, 3), (2, 1)):
        monkeypatch.setattr(psutil, "virtual_memory", lambda a=available_gib: type(
            "mem", (), {"available": a * 2**30})())
        assert local_workers(cfg) == workers, available_gib
    cfg.executor.workers = 5  # what the config says, whatever the machine
    assert local_workers(cfg) == 5
