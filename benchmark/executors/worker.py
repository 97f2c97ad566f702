"""A job as a worker runs it, the same on every executor (this process, a worker process, a Ray
worker): what a worker keeps between its jobs, and how it reports a job that raised."""

from __future__ import annotations

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.frames import FrameStore
from scenecl.benchmark.errors import DiskFullError
from scenecl.benchmark.executors.base import JobError, JobTask
from scenecl.benchmark.pipeline.job import JobEnv, JobResult, run_job
from scenecl.benchmark.runtime.allocator import MALLOC_ENV
from scenecl.benchmark.runtime.device import resolve_device
from scenecl.benchmark.tracking.tracker import Tracker, local_artifacts, make_avalanche_logger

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
