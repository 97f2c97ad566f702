"""The local executor's worker processes under faults, on the smoke grid's fine-tuning jobs
(tests/test_process_executor.py has the grid and its helpers): a job that raises stopping the
run in one line, a worker killed mid-job, its jobs run again; SIGTERM stopping the workers at
once, and the rerun finishing the run. Workers are real forked processes, found through
``/proc`` and killed by PID."""

import os
import signal
import threading
import time
from pathlib import Path

import forked
from in_process import scenecl
from servers import killed_on_exit
from test_process_executor import (
    finetune_grid,
    is_fork_server,
    metrics_lines,
    the_grids_lines,
    workers_of,
)

from scenecl.benchmark.cli import main

TIMEOUT = 600


def start_run(path: Path) -> forked.Forked:
    """``scenecl run --config PATH`` in a process of its own (the tests' ``testlab`` importable)."""
    return forked.start("run", "--config", path)


def wait_for_workers(proc: forked.Forked, n: int, timeout: float = TIMEOUT) -> list[int]:
    deadline = time.time() + timeout
    while time.time() < deadline:
        assert proc.poll() is None, proc.stderr.read()
        if len(found := workers_of(proc.pid)) >= n:
            return found
        time.sleep(0.2)
    raise AssertionError(f"the run never had {n} workers")


def test_a_job_that_raises_stops_the_run_with_one_line(smoke_cfg, tmp_path):
    # on_error=stop terminates the workers mid-job: nothing of theirs (such as a semaphore
    # Python warns about at exit) may follow the one-line error
    from testlab.failing import MESSAGE

    proc = start_run(finetune_grid(smoke_cfg, tmp_path, ["testlab.failing:make_failing"]))
    with killed_on_exit(proc):
        _, err = proc.communicate(timeout=TIMEOUT)
    assert proc.returncode == 2, err
    last = err.strip().splitlines()[-1]
    assert last.startswith("scenecl run: error: job testlab.failing") and MESSAGE in last, err
    assert "Traceback" not in err and "leaked" not in err, err


def test_a_worker_killed_mid_job_has_its_jobs_run_again(smoke_cfg, tmp_path, smoke_grid, capsys):
    """The run in this process; a thread kills one of its workers."""
    done = threading.Event()  # the run ended: the killer gives up

    def kill_a_worker():
        deadline = time.time() + TIMEOUT
        while time.time() < deadline and not done.is_set():
            if found := workers_of(os.getpid()):
                time.sleep(1.0)  # inside its first job
                try:
                    os.kill(found[0], signal.SIGKILL)
                except ProcessLookupError:  # it ended first (an earlier pool's, leaving)
                    continue
                return killed.append(found[0])
            time.sleep(0.2)

    killed = []
    killer = threading.Thread(target=kill_a_worker, daemon=True)
    killer.start()
    try:
        code = main(["run", "--config", str(finetune_grid(smoke_cfg, tmp_path))])
    finally:
        done.set()
        killer.join(timeout=60)
    err = capsys.readouterr().err
    assert killed and code == 0, err
    assert "is run again: its worker process died (try 1 of 3)" in err
    assert metrics_lines(tmp_path) == the_grids_lines(smoke_grid)


def test_sigterm_stops_the_workers_at_once_and_the_rerun_finishes(smoke_cfg, tmp_path,
                                                                  smoke_grid, capfd):
    path = finetune_grid(smoke_cfg, tmp_path)
    proc = start_run(path)
    with killed_on_exit(proc):
        workers = wait_for_workers(proc, 2)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert "interrupted; rerun the same command to resume" in err and "Traceback" not in err
    # a live worker has its fork server's command line; a dead one has none
    assert not [w for w in workers if is_fork_server(w)]

    rerun = scenecl(capfd, "run", "--config", path)  # in this process: not stopped
    assert rerun.returncode == 0, rerun.stderr
    assert metrics_lines(tmp_path) == the_grids_lines(smoke_grid)


def test_an_interrupt_while_a_worker_starts_waits_until_it_has_started():
    # SIGTERM in the middle of spawning a worker left it reading a half-written pipe: it died
    # with a traceback (EOFError in spawn_main) that no clean stop could catch
    from scenecl.benchmark.executors.local import interrupts_held

    seen: list[str] = []
    previous = signal.signal(signal.SIGTERM, lambda *_: seen.append("handled"))
    # Python's own Ctrl-C handler (a test worker may ignore SIGINT)
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with interrupts_held():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)  # time enough for the handler, were it not held
            seen.append("block ended")
        assert seen == ["block ended", "handled"]
        assert signal.getsignal(signal.SIGTERM) is not previous  # the test's, put back
        try:
            with interrupts_held():
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(0.05)
                seen.append("not interrupted")
        except KeyboardInterrupt:
            seen.append("interrupted after")
        assert seen[2:] == ["not interrupted", "interrupted after"]
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
