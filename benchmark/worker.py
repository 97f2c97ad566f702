"""What a worker process (the local executor's or a Ray worker) keeps between its jobs, and how
it reports a job that raised."""

from __future__ import annotations

import traceback

from scenecl.benchmark.allocator import MALLOC_ENV
from scenecl.benchmark.config import Config
from scenecl.benchmark.errors import UserError

# the jobs' own progress bars stay quiet on the workers: the driver shows one bar over jobs;
# their malloc keeps freed memory for the next training step
WORKER_ENV = {"TQDM_DISABLE": "1", **MALLOC_ENV}

_STATE: dict = {}  # per process: the frame store and MLflow tracker of its run


def worker_state(cfg: Config, run_name: str, uri: str):
    """The process's frame store (memoised frames) and MLflow tracker for jobs of this run and
    config, made by its first such job and reused by the next."""
    from scenecl.benchmark.data.frames import FrameStore
    from scenecl.benchmark.tracking import Tracker, local_artifacts

    key = (cfg.hash(), run_name, uri)
    if _STATE.get("key") != key:
        _STATE.update(key=key, frames=FrameStore(cfg), tracker=Tracker(
            uri, run_name, cfg.tracking.experiment, local_artifacts(uri, cfg.runs_dir),
            cfg.executor.wait_timeout_s))
    return _STATE["frames"], _STATE["tracker"]


def job_env(cfg: Config, run_name: str, uri: str, run_id: str):
    """The :class:`~scenecl.benchmark.pipeline.job.JobEnv` of a job whose MLflow run is
    ``run_id``: the config's device, this process's frames, a logger into that run."""
    from scenecl.benchmark.device import resolve_device
    from scenecl.benchmark.pipeline.job import JobEnv
    from scenecl.benchmark.tracking import make_avalanche_logger

    frames, tracker = worker_state(cfg, run_name, uri)
    return JobEnv(device=resolve_device(cfg.device), frames=frames,
                  loggers=[make_avalanche_logger(tracker, run_id)])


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
