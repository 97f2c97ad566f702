"""The local executor's worker processes: jobs side by side on this machine.

With ``executor.workers`` above 1 (by default one per ``cpus_per_job`` cores when the jobs run
on the CPU) each job runs in one of that many spawned processes with ``cpus_per_job`` torch
threads, as a Ray worker runs it, so the numbers are the same as Ray's and as one job at a time
with those threads. A job starts once the job it starts from has finished; the jobs take the
plan's order otherwise.

The driver keeps every guarantee of one job at a time (:class:`~scenecl.benchmark.runner.Runner`):
it alone starts and ends the MLflow runs and writes the records; a job that raised has its run
FAILED, and the run stops or goes on (``on_error``); the jobs of a worker that died (killed, out
of memory) run again from their start in new workers, up to ``max_retries`` times; Ctrl-C or
SIGTERM stops the workers at once and marks their runs KILLED.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
from collections import Counter
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass

from scenecl.benchmark.config import Config
from scenecl.benchmark.errors import DiskFullError
from scenecl.benchmark.files import HOST
from scenecl.benchmark.pipeline.job import Job, JobInputs, JobOutputs, JobResult, dependency
from scenecl.benchmark.worker import WORKER_ENV, JobError, job_env

log = logging.getLogger(__name__)


def local_workers(cfg: Config) -> int:
    """How many jobs the local executor runs side by side (``executor.workers``): by default
    one per ``cpus_per_job`` cores, but no more than the available memory holds (each worker
    keeps its own frames: on a many-core machine one per core would exhaust it)."""
    ex = cfg.executor
    if ex.workers is not None:
        return ex.workers
    import psutil

    from scenecl.benchmark.device import resolve_device

    if resolve_device(cfg.device).type != "cpu":
        return 1  # one GPU: the jobs take turns on it
    by_cores = len(os.sched_getaffinity(0)) // ex.cpus_per_job
    available = psutil.virtual_memory().available
    by_memory = int(available // (ex.memory_per_job_gb * 2**30))
    if by_memory < by_cores:
        log.info("%d workers, not %d: %.0f GiB of memory available, executor.memory_per_job_gb "
                 "is %g", max(1, by_memory), by_cores, available / 2**30, ex.memory_per_job_gb)
    return max(1, min(by_cores, by_memory))


# -- in a worker -------------------------------------------------------------------------------
def _start_worker(threads: int) -> None:
    """Each worker: ``threads`` torch threads; Ctrl-C is the driver's to handle (it stops us)."""
    import threading

    from tqdm import tqdm

    from scenecl.benchmark.device import configure_threads

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    configure_threads(threads)
    # tqdm's default lock is a multiprocessing semaphore: a worker the driver terminates would
    # leave it behind, and Python warns of it after scenecl's one-line error
    tqdm.set_lock(threading.RLock())


def job_in_worker(cfg: Config, run_name: str, uri: str, job: Job, inputs: JobInputs,
                  outputs: JobOutputs, run_id: str) -> JobResult:
    """Run one job into its MLflow run (the driver started it); an error comes back as a
    :class:`JobError`, whatever its type."""
    from scenecl.benchmark.pipeline.job import run_job

    env = job_env(cfg, run_name, uri, run_id)
    try:
        return run_job(cfg, job, inputs, outputs, env)
    except DiskFullError:  # the machine's fault, not the job's: the driver says it in one line
        raise
    except Exception as e:
        raise JobError.caught(job.id, HOST, e) from None


# -- in the driver -----------------------------------------------------------------------------
@dataclass
class Running:
    job: Job
    run_id: str
    tags: dict
    pool: ProcessPoolExecutor


@contextlib.contextmanager
def _worker_environment():
    """The workers are spawned (when a job is submitted) with :data:`WORKER_ENV`; this process's
    own progress bar is made already."""
    before = {k: os.environ.get(k) for k in WORKER_ENV}
    os.environ.update(WORKER_ENV)
    try:
        yield
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


class ProcessExecutor:
    """Run a :class:`~scenecl.benchmark.runner.Runner`'s jobs in ``workers`` processes here."""

    def __init__(self, runner, workers: int):
        self.runner = runner
        self.cfg = runner.cfg
        self.workers = workers
        self.threads = runner.cfg.executor.cpus_per_job

    def _pool(self) -> ProcessPoolExecutor:
        return ProcessPoolExecutor(self.workers, multiprocessing.get_context("spawn"),
                                   initializer=_start_worker, initargs=(self.threads,))

    def run(self, todo: list[Job]) -> None:
        from scenecl.benchmark.device import resolve_device
        from scenecl.benchmark.progress import Progress
        from scenecl.benchmark.provenance import machine

        r = self.runner
        r.nodes = [{**machine(resolve_device(self.cfg.device)), "torch_threads": self.threads,
                    "workers": self.workers}]
        with Progress(total=len(todo), desc=f"run {r.run_name} ({self.workers} workers)",
                  unit="job") as bar, _worker_environment():
            self._run(list(todo), bar)

    def _run(self, waiting: list[Job], bar) -> None:
        r, ex = self.runner, self.cfg.executor
        running: dict[Future, Running] = {}
        failed: dict[Job, str] = {}
        deaths: Counter[Job] = Counter()
        pool = self._pool()
        try:
            while waiting or running:
                self._start_ready(waiting, running, failed, pool, bar)
                finished, _ = wait(running, return_when=FIRST_COMPLETED)
                for future in finished:
                    it = running.pop(future)
                    try:
                        result = future.result()
                    except BrokenProcessPool:
                        deaths[it.job] += 1
                        error = (f"its worker process died (try {deaths[it.job]} of "
                                 f"{ex.max_retries + 1})")
                        r.fail_job(it.run_id, "FAILED", error=error, node=HOST)
                        if deaths[it.job] <= ex.max_retries:
                            log.warning("job %s is run again: %s", it.job.id, error)
                            waiting.insert(0, it.job)
                            if it.pool is pool:  # a new pool, once per broken one
                                pool.shutdown(wait=False)
                                pool = self._pool()
                            continue
                        r.job_failed(it.job, JobError(it.job.id, HOST, f"{error}: out of "
                                                      "memory, or killed?"), failed)
                    except JobError as e:
                        r.fail_job(it.run_id, "FAILED", error=e.error, node=e.node)
                        r.job_failed(it.job, e, failed)
                    else:
                        r.record_job(it.job, it.run_id, it.tags, result)
                    bar.update()
        except BaseException:
            self._stop(pool, running)
            raise
        pool.shutdown()
        r.raise_failures(failed)

    def _start_ready(self, waiting: list[Job], running: dict[Future, Running],
                     failed: dict[Job, str], pool: ProcessPoolExecutor, bar) -> None:
        """Submit the first waiting jobs whose dependency has finished, while a worker is free
        (a job is submitted when it can start, so its MLflow run is RUNNING only while it runs)."""
        r = self.runner
        busy = {it.job for it in running.values()}
        for job in list(waiting):
            if len(running) >= self.workers:
                break
            prev = dependency(self.cfg, r.specs, job)
            if prev in waiting or prev in busy:
                continue
            waiting.remove(job)
            if r.after_failure(job, failed):
                bar.update()
                continue
            run_id, tags = r.start_job(job)
            future = pool.submit(job_in_worker, self.cfg, r.run_name, r.tracking_uri, job,
                                 r.inputs(job), r.outputs(job), run_id)
            running[future] = Running(job, run_id, tags, pool)
            busy.add(job)  # its dependents wait for it

    def _stop(self, pool: ProcessPoolExecutor, running: dict[Future, Running]) -> None:
        """Stop every worker now (their jobs are redone by a rerun) and mark their runs KILLED."""
        for child in multiprocessing.active_children():  # the pools' workers
            child.terminate()
        pool.shutdown(wait=True, cancel_futures=True)
        for it in running.values():
            self.runner.fail_job(it.run_id, "KILLED", error="interrupted")
