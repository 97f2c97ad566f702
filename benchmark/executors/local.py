"""The local executor: jobs side by side in worker processes on this machine.

With ``executor.workers`` above 1 (by default one per ``cpus_per_job`` cores when the jobs run
on the CPU) each job runs in one of that many worker processes with ``cpus_per_job`` torch
threads, as a Ray worker runs it, so the numbers are the same as Ray's and as one job at a time
with those threads. The workers fork from a server process that has imported a job's code once
(``forkserver``), where each would spend seconds importing it anew; that server is no fork of
the driver, so it holds no CUDA context or thread pool that a fork could not take along. A
worker that dies (killed, out of memory) breaks its pool: each of the pool's jobs comes back
:class:`~.base.WorkerLost`, and the next job starts a new pool.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
import signal
import sys
import threading
from collections.abc import Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from multiprocessing import reduction
from pathlib import Path
from typing import Any

import psutil
from tqdm import tqdm

from scenecl.benchmark.config import Config
from scenecl.benchmark.errors import DiskFullError
from scenecl.benchmark.executors.base import Finished, JobError, JobTask, Outcome, WorkerLost
from scenecl.benchmark.executors.inline import prepare_here
from scenecl.benchmark.executors.worker import WORKER_ENV, execute, worker_state
from scenecl.benchmark.files import HOST
from scenecl.benchmark.pipeline.job import Job, JobResult
from scenecl.benchmark.runtime.device import configure_threads, resolve_device
from scenecl.benchmark.tracking.provenance import machine

log = logging.getLogger(__name__)


def local_workers(cfg: Config) -> int:
    """How many jobs the local executor runs side by side (``executor.workers``): by default
    one per ``cpus_per_job`` cores, but no more than the available memory holds (each worker
    keeps its own frames: on a many-core machine one per core would exhaust it)."""
    ex = cfg.executor
    if ex.workers is not None:
        return ex.workers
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
@dataclass
class DriverState:
    """What a worker takes from the driver as it starts: the import path, the environment, and
    standard output and error (so that the driver's capture of them holds the workers' lines).
    A forked worker would otherwise have its fork server's, which are the driver's as they were
    when the server started, for an earlier run of the same process perhaps."""

    path: list[str] = field(default_factory=lambda: list(sys.path))
    environ: dict[str, str] = field(default_factory=lambda: dict(os.environ))
    streams: tuple[Any, ...] = ()  # in a worker: the driver's stdout and stderr (DupFd)

    def __reduce__(self) -> tuple[Any, ...]:
        # pickled as a worker starts: the file descriptors travel with its start-up data
        return DriverState, (self.path, self.environ, (reduction.DupFd(1), reduction.DupFd(2)))

    def adopt(self) -> None:
        """In the worker: take them on."""
        sys.path[:] = self.path
        os.environ.clear()
        os.environ.update(self.environ)
        for fd, stream, dup in zip((1, 2), (sys.stdout, sys.stderr), self.streams, strict=True):
            stream.flush()
            os.dup2(inherited := dup.detach(), fd)
            os.close(inherited)


def _start_worker(threads: int, driver: DriverState) -> None:
    """Each worker: the driver's state as it is now, ``threads`` torch threads; Ctrl-C is the
    driver's to handle (it stops us)."""
    driver.adopt()
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    configure_threads(threads)
    # tqdm's default lock is a multiprocessing semaphore: a worker the driver terminates would
    # leave it behind, and Python warns of it after scenecl's one-line error
    tqdm.set_lock(threading.RLock())


def job_in_worker(task: JobTask) -> JobResult:
    return execute(task, HOST, *worker_state(task.cfg, task.run_name, task.tracking_uri))


# -- in the driver -----------------------------------------------------------------------------
# what the fork server imports before it forks a worker: a job's code, and MLflow's client
PRELOAD = [__name__, "mlflow.tracking"]


def _worker_context() -> multiprocessing.context.ForkServerContext:
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload(PRELOAD)
    return ctx


@contextlib.contextmanager
def _worker_environment() -> Iterator[None]:
    """The fork server starts (when the first job is submitted) with :data:`WORKER_ENV`, which
    its workers inherit; this process's own progress bar is made already."""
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


INTERRUPTS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def interrupts_held() -> Iterator[None]:
    """Ctrl-C and SIGTERM wait until the block ends, then act as they would have. Starting a
    worker writes its start-up data down a pipe; an interrupt in the middle leaves the worker
    reading a closed pipe, to die with a traceback, and it is no child yet that the clean stop
    could terminate. Only the main thread handles signals, so elsewhere nothing is held."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    handlers = {s: signal.getsignal(s) for s in INTERRUPTS}
    held: list[int] = []
    for s in INTERRUPTS:
        signal.signal(s, lambda signum, _frame: held.append(signum))
    try:
        yield
    finally:
        for s, handler in handlers.items():
            if handler is not None:  # None: set outside Python, left as it is
                signal.signal(s, handler)
        if held:  # the first one, to its own handler
            signal.raise_signal(held[0])


class LocalExecutor:
    """Runs jobs in ``workers`` worker processes here."""

    names_nodes = False

    def __init__(self, cfg: Config, workers: int):
        self.cfg = cfg
        self.slots = workers
        self.label = f" ({workers} workers)"
        self.threads = cfg.executor.cpus_per_job
        self.pool: ProcessPoolExecutor | None = None
        self.running: dict[Future, tuple[Job, ProcessPoolExecutor]] = {}
        self._env = contextlib.ExitStack()
        self._env_set = False

    def __enter__(self) -> LocalExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        if self.pool is not None:
            self.pool.shutdown()
        self._env.close()

    def prepare(self, seconds: dict[str, float]) -> list[Path]:
        return prepare_here(self.cfg, seconds)  # in this process, before any worker

    def nodes(self) -> list[dict]:
        return [{**machine(resolve_device(self.cfg.device)), "torch_threads": self.threads,
                 "workers": self.slots}]

    def submit(self, task: JobTask) -> None:
        if self.pool is None:
            if not self._env_set:  # after the driver's progress bar is made
                self._env.enter_context(_worker_environment())
                self._env_set = True
            self.pool = ProcessPoolExecutor(self.slots, _worker_context(),
                                            initializer=_start_worker,
                                            initargs=(self.threads, DriverState()))
        with interrupts_held():  # a submit may start a worker
            self.running[self.pool.submit(job_in_worker, task)] = (task.job, self.pool)

    def collect(self) -> list[tuple[Job, Outcome]]:
        finished, _ = wait(self.running, return_when=FIRST_COMPLETED)
        out: list[tuple[Job, Outcome]] = []
        for future in finished:
            job, pool = self.running.pop(future)
            try:
                out.append((job, Finished(future.result(), HOST)))
            except BrokenProcessPool:
                out.append((job, WorkerLost(HOST)))
                if pool is self.pool:  # a new pool, once per broken one
                    pool.shutdown(wait=False)
                    self.pool = None
            except (JobError, DiskFullError) as e:
                out.append((job, e))
        return out

    def cancel(self) -> None:
        for child in multiprocessing.active_children():  # the pools' workers
            child.terminate()
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
            self.pool = None
        self.running.clear()
