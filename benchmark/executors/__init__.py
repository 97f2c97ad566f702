"""Where a run's jobs run: :mod:`~.inline` (this process), :mod:`~.local` (worker processes on
this machine) and :mod:`~.ray` (a Ray cluster), behind one protocol (:mod:`~.base`). An executor
only places jobs; what happens to a job (its MLflow run, its record, a retry, a failure) is the
runner's, the same on every executor (:meth:`scenecl.benchmark.runs.runner.Runner.run_jobs`)."""

from scenecl.benchmark.executors.base import Executor, Finished, JobTask, Outcome, WorkerLost

__all__ = ["Executor", "Finished", "JobTask", "Outcome", "WorkerLost"]
