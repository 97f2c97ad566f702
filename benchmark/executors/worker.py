"""A job as a worker runs it, the same on every executor (this process, a worker process, a Ray
worker): what a worker keeps between its jobs, and how it reports a job that raised."""

from __future__ import annotations

import traceback
from typing import TYPE_CHECKING

from scenecl.benchmark.allocator import MALLOC_ENV
from scenecl.benchmark.config import Config
from scenecl.benchmark.data.frames import FrameStore
from scenecl.benchmark.device import resolve_device
from scenecl.benchmark.errors import DiskFullError, UserError
from scenecl.benchmark.pipeline.job import JobEnv, JobResult, run_job
from scenecl.benchmark.tracking import Tracker, local_artifacts, make_avalanche_logger

if TYPE_CHECKING:
    from scenecl.benchmark.executors.base import JobTask

# the jobs' own progress bars stay quiet on the workers: the driver shows one bar over jobs;
# their malloc keeps freed memory for the next training step
WORKER_ENV = {"TQDM_DISABLE": "1", **MALLOC_ENV}

_STATE: dict = {}  # per process: the frame store and MLflow tracker of its run


def worker_state(cfg: Config, run_name: str, uri: str) -> tuple[FrameStore, Tracker]:
    """The process's frame store (memoised frames) and MLflow tracker for jobs of this run and
    config, made by its first such job and reused by the next."""
    key = (cfg.hash(), run_name, uri)
    if _STATE.get("key") != key:
        _STATE.update(key=key, frames=FrameStore(cfg), tracker=Tracker(
            uri, run_name, cfg.tracking.experiment, local_artifacts(uri, cfg.runs_dir),
            cfg.executor.wait_timeout_s))
    return _STATE["frames"], _STATE["tracker"]


def execute(task: JobTask, node: str, frames: FrameStore, tracker: Tracker) -> JobResult:
    """Run one job, its Avalanche metrics into its MLflow run. Any error of the job comes back
    as a :class:`JobError` (it travels from a worker process or node to the driver); a full
    disk is the machine's fault, not the job's, and stays a :class:`DiskFullError`."""
    cfg = task.cfg
    env = JobEnv(device=resolve_device(cfg.device), frames=frames,
                 loggers=[make_avalanche_logger(tracker, task.run_id)])
    try:
        return run_job(cfg, task.job, task.inputs, task.outputs, env)
    except DiskFullError:
        raise
    except Exception as e:
        raise JobError.caught(task.job.id, node, e) from None


def describe(e: Exception) -> str:
    """A job's error in one line: a user error's message as it is, others with their type."""
    return str(e) if isinstance(e, UserError) else f"{type(e).__name__}: {e}"


class JobError(Exception):
    """A job raised: not retried (the same inputs raise again). Carries where and what, and the
    traceback (text: it travels from a worker process or node to the driver)."""

    def __init__(self, job: str, node: str, error: str, trace: str = ""):
        super().__init__(job, node, error, trace)  # the arguments are what a pickle keeps
        self.job, self.node, self.error, self.trace = job, node, error, trace

    @classmethod
    def caught(cls, job: str, node: str, e: Exception) -> JobError:
        """The error of a job that raised ``e``, with its traceback."""
        return cls(job, node, describe(e), "".join(traceback.format_exception(e)))

    def __str__(self) -> str:
        return f"job {self.job} failed on {self.node}: {self.error}"
