"""``scenecl run``: the grid of strategies × scenes × rounds × seeds.

The runner plans (:func:`scenecl.benchmark.pipeline.job.plan`), runs each job
(:func:`~scenecl.benchmark.pipeline.job.run_job`, a pure function of config, job and input
checkpoints) and records what it returns. Nothing in it depends on which strategy a job runs.

Each job's measurements are written to ``runs/<run>/jobs/<job>.json`` when it finishes and its
weights to ``runs/<run>/checkpoints/``, both atomically: a rerun skips finished jobs, a killed job
is redone from its start (deterministically, so with the same numbers), and ``--force`` redoes
everything. ``results/<run>/metrics.csv`` is rebuilt from the records, then the report.
"""

from __future__ import annotations

import contextlib
import csv
import fcntl
import json
import logging
import os
import socket
import time
from collections import Counter
from pathlib import Path

import yaml

from scenecl.benchmark.config import Config, identity, save_config
from scenecl.benchmark.errors import DiskFullError, JobFailedError, UserError
from scenecl.benchmark.executors import Executor, JobTask, WorkerLost
from scenecl.benchmark.executors.base import JobError
from scenecl.benchmark.executors.inline import InlineExecutor
from scenecl.benchmark.executors.local import LocalExecutor, local_workers
from scenecl.benchmark.executors.ray import RayExecutor
from scenecl.benchmark.files import (
    atomic_open,
    save_npz_atomic,
    sweep_temp_files,
    write_json_atomic,
    write_text_atomic,
)
from scenecl.benchmark.home import project_path
from scenecl.benchmark.metrics.continual import backward_transfer, forgetting
from scenecl.benchmark.models.checkpoint import CorruptCheckpointError, load_checkpoint
from scenecl.benchmark.models.pretrained import pretrained_path
from scenecl.benchmark.pipeline.job import Job, JobInputs, JobOutputs, JobResult, plan
from scenecl.benchmark.pipeline.measurement import (
    COLUMNS,
    ONLINE_TIMING_COLUMNS,
    PRED,
    TIMING_COLUMNS,
    TIMINGS_FILE,
    Measurement,
)
from scenecl.benchmark.pipeline.prepare import timed
from scenecl.benchmark.report.headline import headline
from scenecl.benchmark.report.sources import from_results
from scenecl.benchmark.report.writer import write_report
from scenecl.benchmark.runtime.progress import Progress
from scenecl.benchmark.tracking.provenance import stage_times, write_provenance
from scenecl.benchmark.tracking.tracker import (
    Tracker,
    TrackingError,
    local_artifacts,
    measurement_metrics,
)
from scenecl.benchmark.tracking.view import save_compare_view, view_url
from scenecl.strategies.registry import resolve_all
from scenecl.strategies.spec import StrategySpec

log = logging.getLogger(__name__)
# what tells the MLflow runs of a run's jobs apart (their params, with the strategy's own settings)
RUN_PARAMS = ("strategy", "round", "seed", "scene", "selection")


def read_record(path: Path) -> dict | None:
    """A job's record, or None if it has none; a damaged one (a torn or edited file) is None
    too: the job is redone."""
    if not path.is_file():
        return None
    try:
        rec = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        log.warning("job record %s is damaged (%s): the job is redone", path, e)
        return None
    if not isinstance(rec, dict) or not isinstance(rec.get("rows"), list):
        log.warning("job record %s is damaged (no rows): the job is redone", path)
        return None
    return rec


@contextlib.contextmanager
def run_lock(path: Path, run_name: str):
    """One ``scenecl run`` per run name at a time: a second one is refused, naming the first."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            f.seek(0)
            holder = f.read().strip() or "another process"
            raise UserError(f"run {run_name!r} is in progress ({holder}); wait for it to end, "
                            "or pick another --run-name") from None
        f.seek(0)
        f.truncate()
        f.write(f"PID {os.getpid()} on {socket.gethostname()}")
        f.flush()
        try:
            yield
        finally:
            f.seek(0)
            f.truncate()
            fcntl.flock(f, fcntl.LOCK_UN)


class Runner:
    def __init__(self, cfg: Config, run_name: str, tracking_uri: str,
                 specs: dict[str, StrategySpec] | None = None, force: bool = False):
        self.cfg = cfg
        self.specs = specs if specs is not None else resolve_all(cfg)
        self.run_name = run_name
        self.force = force
        self.run_dir = project_path(cfg.runs_dir) / run_name
        self.results_dir = project_path(cfg.results_dir) / run_name
        self.tracking_uri = tracking_uri
        self.jobs = plan(cfg, self.specs)
        self._tracker: Tracker | None = None
        self.nodes: list[dict] | None = None  # the machines an executor ran the jobs on
        self.seconds: dict[str, float] = {}  # wall time of each stage this process ran
        self.headline: str | None = None  # the run's last line (:mod:`~.report.headline`)

    # -- bookkeeping ----------------------------------------------------------------------
    def _check_same_config(self) -> None:
        path = self.run_dir / "config.yaml"
        if path.is_file():
            if identity(yaml.safe_load(path.read_text())) != self.cfg.identity():
                raise UserError(
                    f"run {self.run_name!r} in {self.run_dir} was made with another config "
                    f"({path}). Its results are kept: pick another --run-name, or pass --force "
                    "to redo it with this config"
                )
        save_config(self.cfg, path)
        save_config(self.cfg, self.results_dir / "config.yaml")

    def _move_aside(self) -> None:
        """``--force``: the earlier run (files and MLflow runs) is kept under another name."""
        stamp = time.strftime("%Y%m%d-%H%M%S")
        aside = f"{self.run_name}.replaced-{stamp}"
        for folder in (self.run_dir, self.results_dir):
            if folder.exists():
                folder.rename(folder.with_name(aside))
                print(f"--force: moved the earlier {folder} to {folder.with_name(aside)}",
                      flush=True)
        self.tracker.retire(aside)

    def pretrained(self, seed: int) -> Path:

        return pretrained_path(self.cfg, seed)

    def record_path(self, job: Job) -> Path:
        return self.run_dir / "jobs" / f"{job.id}.json"

    def ckpt_path(self, job: Job) -> Path:
        return self.run_dir / "checkpoints" / f"{job.id}.pt"

    def log_path(self, job: Job) -> Path:
        """The traceback of the job's last failure (removed once it finishes)."""
        return self.run_dir / "jobs" / f"{job.id}.log"

    def memory_path(self, job: Job) -> Path:
        return self.run_dir / "memory" / f"{job.id}.npz"

    def done(self, job: Job) -> bool:
        """Finished earlier with this config, and its checkpoint is intact (a record of another
        config, or a job whose checkpoint is damaged, is redone)."""
        rec = read_record(self.record_path(job))
        if rec is None or rec.get("config_hash") != self.cfg.hash():
            return False
        if job.is_reference:
            return True

        path = self.ckpt_path(job)
        try:  # non-finite weights are not redone: the same job would make them again
            load_checkpoint(path) if path.is_file() else None
        except CorruptCheckpointError as e:
            log.warning("job %s is redone: its checkpoint is damaged (%s)", job.id, e)
            return False
        if not path.is_file():
            log.warning("job %s is redone: its checkpoint %s is missing", job.id, path)
            return False
        return True

    @property
    def tracker(self) -> Tracker:
        """The run's MLflow runs: open while :meth:`run` runs."""
        if self._tracker is None:
            raise RuntimeError("the tracker is open only while Runner.run runs")
        return self._tracker

    # -- the run --------------------------------------------------------------------------
    def run(self) -> Path:
        """Run what is left of the plan, then write and log the results. Every step of the end
        is redone by a rerun, so a run interrupted there is completed."""
        with run_lock(self.run_dir.parent / f".{self.run_name}.lock", self.run_name):
            self._tracker = Tracker(self.tracking_uri, self.run_name, self.cfg.tracking.experiment,
                                   local_artifacts(self.tracking_uri, self.cfg.runs_dir),
                                   self.cfg.executor.wait_timeout_s)
            try:
                if self.force:
                    self._move_aside()
                self._check_same_config()
                self._save_view()
                for folder in (self.run_dir, self.results_dir):
                    sweep_temp_files(folder)
                todo = [j for j in self.jobs if not self.done(j)]
                log.info("run %s: %d jobs, %d to do", self.run_name, len(self.jobs), len(todo))
                self.tracker.log_config(self.results_dir / "config.yaml")
                if todo:
                    with self._executor() as executor:
                        # the data and the pre-training time themselves (on Ray: one task)
                        self.link_pretraining(executor.prepare(self.seconds))
                        self.nodes = executor.nodes()
                        with timed(self.seconds, "jobs"):
                            self.run_jobs(executor, todo)
                else:
                    print(f"run {self.run_name}: all {len(self.jobs)} jobs finished earlier "
                          "(--force redoes)")
                with timed(self.seconds, "report"):
                    self._log_untracked()
                    path = self.write_metrics()
                    self.tracker.log_artifact(self.tracker.parent_id, write_provenance(
                        self.cfg, self.results_dir, (len(todo), len(self.jobs)), self.nodes,
                        self.seconds))
                    self._log_results(self.write_report())
                if todo:
                    print(f"run {self.run_name}: {stage_times(self.seconds)}")
                if self.headline:
                    print(f"run {self.run_name}: {self.headline}")
            except BaseException as e:
                status = "KILLED" if isinstance(e, KeyboardInterrupt) else "FAILED"
                with contextlib.suppress(TrackingError):
                    self.tracker.stop_all(status)
                raise
            self.tracker.end()
        return path

    def _save_view(self) -> None:
        """Save the run's view in MLflow (its networks and pseudo-labels compared) and say
        where it opens."""

        vid = save_compare_view(self.tracker)
        if self.tracking_uri.startswith(("http://", "https://")):
            print(f"MLflow view: {view_url(self.tracking_uri, self.tracker.experiment_id, vid)}")
        else:
            url = view_url("http://127.0.0.1:5000", self.tracker.experiment_id, vid)
            print(f"MLflow view: `mlflow ui --backend-store-uri {self.tracking_uri}`, then {url}")

    def _log_results(self, report_files: list[Path]) -> None:
        parent = self.tracker.parent_id
        for name in ("metrics.csv", TIMINGS_FILE, "sequential.csv"):  # config.yaml: at start
            if (self.results_dir / name).is_file():
                self.tracker.log_artifact(parent, self.results_dir / name)
        if (self.run_dir / "figures_data").is_dir():  # lets `scenecl report --tracking-uri` draw
            self.tracker.log_artifacts(parent, self.run_dir / "figures_data", "figures_data")
        for f in report_files:
            self.tracker.log_artifact(parent, f, "report")

    def write_report(self) -> list[Path]:
        """Tables, statistics and figures of the run into results/<run> (``scenecl report``)."""

        report = write_report(from_results(self.results_dir.parent, self.run_name),
                              self.results_dir)
        print(f"report: {len(report.files)} files in {report.out}")
        self.headline = headline(report.table)
        return report.files

    def _executor(self) -> Executor:
        """Where the jobs run (``executor.kind``, ``executor.workers``): on Ray, in worker
        processes side by side, or one after another in this process."""
        if self.cfg.executor.kind == "ray":
            return RayExecutor(self.cfg, self.run_name, self.tracking_uri)
        workers = local_workers(self.cfg)
        if workers > 1:
            return LocalExecutor(self.cfg, workers)
        return InlineExecutor(self.cfg, self.tracker)

    def link_pretraining(self, pretrained: list[Path]) -> None:
        """Tag the run with the MLflow runs that trained its networks."""

        ids = [(load_checkpoint(p).get("extra") or {}).get("mlflow_run_id") for p in pretrained]
        self.tracker.link_pretraining([i for i in ids if i])

    def inputs(self, job: Job) -> JobInputs:
        """The job's input checkpoints: the one it starts from, and the scene memories that
        earlier jobs of its chain kept (sequential replay)."""
        prev = self.jobs.after[job]
        memory = []
        spec = self.specs.get(job.strategy)
        if spec is not None and spec.needs_memory and self.cfg.chained:
            k = self.cfg.data.scenes.index(job.scene)
            last = spec.rounds(self.cfg)
            memory = [self.memory_path(Job(job.strategy, s, last, job.seed))
                      for s in self.cfg.data.scenes[:k]]
        pretrained = self.pretrained(job.seed)
        return JobInputs(pretrained=pretrained,
                         start=pretrained if prev is None else self.ckpt_path(prev),
                         scene_memory=memory)

    def job_tags(self, job: Job) -> dict[str, str]:
        spec = self.specs.get(job.strategy)
        selections = spec.selections if spec else ("last",)
        return {**job.tags, "protocol": self.cfg.protocol, "run": self.run_name, "kind": PRED,
                "selection": selections[0]}

    def run_jobs(self, executor: Executor, todo: list[Job]) -> None:
        """The job lifecycle, the same on every executor. A job is started (its MLflow run
        opened here) once the job it starts from has finished and the executor has a slot; it
        ends recorded, or failed (its run FAILED; then the run stops, or goes on without the
        jobs that start from it: ``on_error``), or, when its worker died, is started again up
        to ``max_retries`` times. Ctrl-C, SIGTERM or a full disk stop every job at once, their
        runs KILLED; a rerun redoes them."""
        waiting = list(todo)
        running: dict[Job, tuple[str, dict]] = {}  # job → (MLflow run id, tags)
        failed: dict[Job, str] = {}
        tries: Counter[Job] = Counter()
        with Progress(total=len(todo), desc=f"run {self.run_name}{executor.label}",
                      unit="job") as bar:
            try:
                while waiting or running:
                    self._start_ready(executor, waiting, running, failed, bar)
                    if not running:  # the jobs left start from ones that failed
                        continue
                    for job, outcome in executor.collect():
                        run_id, tags = running.pop(job)
                        if isinstance(outcome, WorkerLost):
                            self._worker_lost(job, run_id, outcome, tries, waiting, failed)
                            if job in waiting:
                                continue
                        elif isinstance(outcome, DiskFullError):
                            self.fail_job(run_id, "FAILED", error="disk full")
                            raise outcome
                        elif isinstance(outcome, JobError):
                            self.fail_job(run_id, "FAILED", error=outcome.error,
                                          node=outcome.node)
                            self.job_failed(job, outcome, failed)
                        else:
                            self.record_job(job, run_id, tags, outcome.result, outcome.node)
                            if executor.names_nodes:
                                bar.write(f"{job.id}: done on {outcome.node}")
                        bar.update()
            except BaseException:
                executor.cancel()
                for run_id, _ in running.values():
                    self.fail_job(run_id, "KILLED", error="interrupted")
                raise
        self.raise_failures(failed)

    def _start_ready(self, executor: Executor, waiting: list[Job], running: dict,
                     failed: dict[Job, str], bar) -> None:
        """Submit the waiting jobs whose input has finished, in plan order, while the executor
        has a free slot (so a job's MLflow run is RUNNING only while the job runs)."""
        queued = set(waiting)  # membership in O(1): a run may hold thousands of jobs
        for job in list(waiting):
            if len(running) >= executor.slots:
                return
            prev = self.jobs.after[job]
            if prev in running or prev in queued:
                continue
            waiting.remove(job)
            queued.discard(job)
            if self.after_failure(job, failed):
                bar.update()
                continue
            run_id, tags = self.start_job(job)
            executor.submit(JobTask(self.cfg, self.run_name, self.tracking_uri, job,
                                    self.inputs(job), self.outputs(job), run_id))
            running[job] = run_id, tags

    def _worker_lost(self, job: Job, run_id: str, lost: WorkerLost, tries: Counter[Job],
                     waiting: list[Job], failed: dict[Job, str]) -> None:
        """A job whose worker died: its run FAILED, and the job waits first in line for
        another try, or, after ``max_retries`` of them, has failed."""
        tries[job] += 1
        most = self.cfg.executor.max_retries + 1
        error = f"{lost.error} (try {tries[job]} of {most})"
        self.fail_job(run_id, "FAILED", error=error, node=lost.node)
        if tries[job] < most:
            log.warning("job %s is run again: %s", job.id, error)
            waiting.insert(0, job)
        else:
            self.job_failed(job, JobError(job.id, lost.node, f"{error}: out of memory, or "
                                          "killed?"), failed)

    def job_failed(self, job: Job, e: JobError, failed: dict[Job, str]) -> None:
        """A job that raised, the same on every executor: its traceback into
        ``runs/<run>/jobs/<job>.log`` (on the console with ``-v``), one line naming the job, the
        error and that file; then the run stops, or goes on without the jobs that start from it
        (``on_error``)."""
        error = e.error
        if e.trace:
            path = self.log_path(job)
            write_text_atomic(path, e.trace)
            error += f" (traceback: {path})"
        line = f"job {job.id} failed on {e.node}: {error}"
        if self.cfg.executor.on_error == "stop":
            raise JobFailedError(f"{line}; the jobs that finished are kept: fix the cause and "
                                 "rerun the same command", e.trace) from None
        log.error("%s", line)
        log.debug("job %s: %s", job.id, e.trace or "no traceback")
        failed[job] = error

    def after_failure(self, job: Job, failed: dict[Job, str]) -> bool:
        """A job that starts from a failed job's checkpoint is not run (``on_error: continue``);
        True when ``job`` is one."""
        prev = self.jobs.after[job]
        if prev in failed:
            failed[job] = f"not run: it starts from {prev.id}, which failed"
            log.error("job %s %s", job.id, failed[job])
        return prev in failed

    def raise_failures(self, failed: dict[Job, str]) -> None:
        if failed:
            first = next(iter(failed.items()))
            raise UserError(
                f"run {self.run_name}: {len(failed)} job(s) did not finish, first {first[0].id}: "
                f"{first[1]}; the others finished and are kept. See the log and their MLflow "
                "runs (FAILED), fix the cause and rerun the same command to finish")

    def outputs(self, job: Job) -> JobOutputs:
        return JobOutputs(self.ckpt_path(job), self.memory_path(job))

    def start_job(self, job: Job) -> tuple[str, dict]:
        """The job's MLflow run (id, tags), before it runs."""
        tags = self.job_tags(job)
        return self.tracker.start_run(job.id, tags, params=self.run_params(tags)), tags

    def run_params(self, tags: dict[str, str]) -> dict:
        """The params of a job's MLflow run (``tags``: :meth:`job_tags`, or a child run's):
        only what differs between the runs of this run, so that MLflow's compare view and
        parallel coordinates show it; the whole config is the parent run's config.yaml."""
        spec = self.specs.get(tags["strategy"])
        own = spec.own_settings(self.cfg) if spec else {}
        return {k: tags[k] for k in RUN_PARAMS} | own

    def fail_job(self, run_id: str, status: str = "FAILED", **tags: str) -> None:
        with contextlib.suppress(TrackingError):
            self.tracker.fail_run(run_id, status, **tags)

    def record_job(self, job: Job, run_id: str, tags: dict, result: JobResult,
                   node: str | None = None) -> None:
        """Keep what a finished job returned: figure data, its record (first, whatever MLflow
        does next), then its MLflow run (with the ``node`` it ran on)."""
        self._save_figure_data(job, result.figures)
        rows = [m.row(run=self.run_name, protocol=self.cfg.protocol, job=job.id, seed=job.seed,
                      scene=job.scene) for m in result.measurements]
        record = {"job": job.tags, "config_hash": self.cfg.hash(), "rows": rows,
                  "pseudo_labels_from": result.labelled_by, "data_issues": result.data_issues,
                  "tracked": False}
        write_json_atomic(self.record_path(job), record)
        self.log_path(job).unlink(missing_ok=True)  # an earlier failure's, now fixed
        if node is not None:
            self.tracker.tag_run(run_id, node=node)
        self._track(job, run_id, tags, result, record)

    def _track(self, job: Job, run_id: str, tags: dict, result: JobResult, record: dict) -> None:
        """Log a job's result into its MLflow run, end it, and mark its record as tracked: with
        the id of the run's parent run, which a fresh store does not have."""
        self._log(job, run_id, result, tags)
        self.tracker.end_run(run_id)
        write_json_atomic(self.record_path(job), {**record, "tracked": self.tracker.parent_id})

    def _log_untracked(self) -> None:
        """Log the jobs whose records this store never received (the server was lost after the
        job finished, or the store is a fresh one): from their records, without redoing them."""
        for job in self.jobs:
            rec = read_record(self.record_path(job))
            # True: tracked by a version that did not say where
            if rec is None or rec.get("tracked", True) in (True, self.tracker.parent_id):
                continue
            run_id, tags = self.start_job(job)
            result = JobResult([Measurement.from_row(r) for r in rec["rows"]])
            self._track(job, run_id, tags, result, rec)
            log.info("logged job %s to MLflow from its record", job.id)

    def _log(self, job: Job, run_id: str, result: JobResult, tags: dict) -> None:
        """Measurements into MLflow runs that each show one scored thing under the same keys
        (``test/accuracy``): the job's network in the job's run, and in runs of their own a
        network of another checkpoint selection and each labelling's pseudo-labels (tag
        ``kind`` pse), so that tags alone tell 1-Pse and GT-Pse from the networks. All are
        children of the run's parent: a search for some of them lists them all, none folded
        under another."""
        by_run: dict[tuple, list[Measurement]] = {}
        for m in result.measurements:
            own = m.kind == PRED and m.selection == tags["selection"]  # and labelling networks
            by_run.setdefault(() if own else (m.strategy, m.round, m.kind, m.selection),
                              []).append(m)
        cost = next((m.cost for m in result.measurements if m.kind == PRED), {})
        for key, ms in by_run.items():
            rid = run_id
            if key:
                strategy, rnd, kind, selection = key
                child = {**tags, "strategy": strategy, "round": str(rnd), "kind": kind,
                         "selection": selection}
                name = f"{job.id}/{selection}" if kind == PRED else \
                    f"{job.id}/{kind}:{strategy}:{rnd}"
                rid = self.tracker.start_run(name, child, params=self.run_params(child))
            for metrics, step in measurement_metrics(ms, job.scene):
                self.tracker.log_metrics(rid, metrics, step=step)
            if ms[0].kind == PRED:  # the job's cost is its networks'
                numeric = {f"cost/{k}": v for k, v in cost.items() if isinstance(v, int | float)}
                self.tracker.log_metrics(rid, numeric)
            if key:
                self.tracker.end_run(rid)
        if result.summaries:
            import tempfile

            with tempfile.TemporaryDirectory() as tmp:
                path = Path(tmp) / f"pseudo_labels_{job.scene}.json"
                path.write_text(json.dumps(result.summaries, indent=1))
                self.tracker.log_artifact(run_id, path)

    def _save_figure_data(self, job: Job, figures: dict) -> None:
        """Arrays for the report's figures (first seed only), merged into
        ``runs/<run>/figures_data/<name>_<scene>.npz``."""
        import numpy as np

        if job.seed != self.cfg.seeds[0]:
            return
        for name, arrays in figures.items():
            path = self.run_dir / "figures_data" / f"{name}_{job.scene}.npz"
            old = dict(np.load(path)) if path.is_file() else {}
            save_npz_atomic(path, **(old | arrays))

    # -- results --------------------------------------------------------------------------
    def write_metrics(self) -> Path:
        """metrics.csv (what was measured) and timings.csv (each job's wall time and peak
        memory, which vary from machine to machine) from the job records."""
        rows, timings = [], []
        for job in self.jobs:
            rec = read_record(self.record_path(job))
            if rec is None:
                raise UserError(f"job {job.id} has no result in {self.run_dir}; rerun to finish")
            rows += rec["rows"]
            if rec["rows"]:  # every row of a job carries its cost
                timings.append(rec["rows"][0])
        path = self.results_dir / "metrics.csv"
        write_csv(path, COLUMNS, rows)
        write_csv(self.results_dir / TIMINGS_FILE, ONLINE_TIMING_COLUMNS
                  if self.cfg.protocol == "online" else TIMING_COLUMNS, timings)
        log.info("wrote %d rows to %s", len(rows), path)
        if self.cfg.chained:
            write_sequential(self.cfg, self.specs, rows, self.results_dir / "sequential.csv")
        print(f"results: {path}")
        return path


SEQUENTIAL_COLUMNS = [
    "strategy", "seed", "kind", "step", "trained_scene", "eval_scene", "accuracy", "miou",
]  # fmt: skip


def write_sequential(cfg: Config, specs: dict[str, StrategySpec], rows: list[dict],
                     path: Path) -> None:
    """The accuracy matrix (after each step, every scene's test score) and, per strategy and
    seed, backward transfer and forgetting of accuracy and mIoU.

    ``kind`` is ``matrix`` (one cell per row), ``bwt`` or ``forgetting``."""
    import numpy as np


    scenes = cfg.data.scenes
    out = []
    for seed in cfg.seeds:
        for name, spec in specs.items():
            want = (name, seed, spec.rounds(cfg), "test", PRED, spec.selections[0])
            R = {m: np.full((len(scenes), len(scenes)), np.nan) for m in ("accuracy", "miou")}
            for r in rows:
                key = (r["strategy"], r["seed"], r["round"], r["stream"], r["kind"],
                       r["selection"])
                if key != want:
                    continue
                t, i = scenes.index(r["scene"]), scenes.index(r["eval_scene"])
                for m in R:
                    R[m][t, i] = r[m]
                out.append({"strategy": name, "seed": seed, "kind": "matrix", "step": t,
                            "trained_scene": r["scene"], "eval_scene": r["eval_scene"],
                            "accuracy": r["accuracy"], "miou": r["miou"]})  # fmt: skip
            for kind, fn in (("bwt", backward_transfer), ("forgetting", forgetting)):
                out.append({"strategy": name, "seed": seed, "kind": kind,
                            **{m: fn(R[m]) for m in R}})  # fmt: skip
    write_csv(path, SEQUENTIAL_COLUMNS, out)


def write_csv(path: Path, columns: list[str], rows: list[dict]) -> None:
    """``rows`` as a CSV of ``columns`` (other keys are left out), written atomically."""
    with atomic_open(path, newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)


__all__ = ["Runner", "write_sequential"]
