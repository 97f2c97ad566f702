"""The inline executor: one job after another in this process (``executor.workers: 1``, or
the jobs of one GPU)."""

from __future__ import annotations

from pathlib import Path

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.frames import FrameStore
from scenecl.benchmark.errors import DiskFullError
from scenecl.benchmark.executors.base import Finished, JobError, JobTask, Outcome
from scenecl.benchmark.executors.worker import execute
from scenecl.benchmark.files import HOST
from scenecl.benchmark.pipeline.job import Job
from scenecl.benchmark.pipeline.prepare import prepare_run
from scenecl.benchmark.runtime.device import configure_threads
from scenecl.benchmark.tracking.tracker import Tracker


def prepare_here(cfg: Config, seconds: dict[str, float]) -> list[Path]:
    """The data and pre-training in this process, on every core."""
    configure_threads()
    return prepare_run(cfg, seconds)


class InlineExecutor:
    """Runs each job when it is collected, with ``cpus_per_job`` threads and the runner's own
    tracker (the job logs into the run the runner opened)."""

    label, slots, names_nodes = "", 1, False

    def __init__(self, cfg: Config, tracker: Tracker):
        self.cfg = cfg
        self.tracker = tracker
        self.frames: FrameStore | None = None
        self.queue: list[JobTask] = []

    def __enter__(self) -> InlineExecutor:
        return self

    def __exit__(self, *exc: object) -> None:
        self.queue.clear()

    def prepare(self, seconds: dict[str, float]) -> list[Path]:
        return prepare_here(self.cfg, seconds)

    def nodes(self) -> None:
        return None  # the run's machine is provenance's own

    def submit(self, task: JobTask) -> None:
        self.queue.append(task)

    def collect(self) -> list[tuple[Job, Outcome]]:
        task = self.queue.pop(0)
        if self.frames is None:
            configure_threads(self.cfg.executor.cpus_per_job)
            self.frames = FrameStore(self.cfg)
        try:
            return [(task.job, Finished(execute(task, HOST, self.frames, self.tracker), HOST))]
        except (JobError, DiskFullError) as e:
            return [(task.job, e)]

    def cancel(self) -> None:
        self.queue.clear()
