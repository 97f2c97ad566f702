"""The executor protocol: submit the jobs that are ready, collect what they came to, cancel.

The runner submits a job once the job it starts from has finished and a slot is free, with its
MLflow run already open (:class:`JobTask`); the executor runs it somewhere and hands back an
:data:`Outcome`. Nothing else crosses: jobs share only files."""

from __future__ import annotations

import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

from scenecl.benchmark.config import Config
from scenecl.benchmark.errors import DiskFullError, UserError
from scenecl.benchmark.pipeline.job import Job, JobInputs, JobOutputs, JobResult


@dataclass(frozen=True)
class JobTask:
    """What a worker needs to run one job into its MLflow run (``run_id``, which the runner
    opens before and closes after, on every executor)."""

    cfg: Config
    run_name: str
    tracking_uri: str
    job: Job
    inputs: JobInputs
    outputs: JobOutputs
    run_id: str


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


@dataclass(frozen=True)
class Finished:
    """The job ran to its end on ``node``."""

    result: JobResult
    node: str


@dataclass(frozen=True)
class WorkerLost:
    """The job's worker died under it (killed, out of memory): the job did not fail, and the
    runner runs it again (``executor.max_retries``)."""

    node: str
    error: str = "its worker process died"


# a job that raised comes back as its JobError (not retried: the same inputs raise again); a
# full disk is the machine's fault, and stops the run
Outcome = Finished | WorkerLost | JobError | DiskFullError


class Executor(Protocol):
    """Places jobs; used as a context manager around a run's jobs (``__exit__`` frees what it
    holds: worker processes, the Ray connection)."""

    label: str  #: after the run's name on its progress bar, e.g. `` (2 workers)``
    slots: int  #: jobs it runs at once
    names_nodes: bool  #: say on which node each job ran (the jobs run on several machines)

    def __enter__(self) -> Executor: ...

    def __exit__(self, *exc: object) -> None: ...

    def prepare(self, seconds: dict[str, float]) -> list[Path]:
        """The data, splits and pre-trained networks, before the first job
        (:func:`~scenecl.benchmark.pipeline.prepare.prepare_run`); the networks' paths."""

    def nodes(self) -> list[dict] | None:
        """The machines the jobs run on, as their workers see them (provenance)."""

    def submit(self, task: JobTask) -> None:
        """Start ``task`` (the runner never submits more than :attr:`slots` at once)."""

    def collect(self) -> list[tuple[Job, Outcome]]:
        """Wait until at least one submitted job has ended; what each that ended came to."""

    def cancel(self) -> None:
        """Stop every submitted job now (a rerun redoes them)."""
