"""MLflow tracking: one store per project, a parent run per ``scenecl run``, a nested run per
adapted network and per labelling, and an Avalanche logger that writes the evaluator's metrics
into it.

Metric keys are ``<stream>/<metric>`` (``test/accuracy``, ``pretrain_test/miou``,
``adapt/corrected``): one column per quantity, sortable across strategies in the UI. What was
measured is in tags: ``strategy``, ``round``, ``kind`` (``pred`` a network, ``pse``
pseudo-labels), ``selection``, ``scene``, ``seed``; a job's params are the few that differ
between jobs, the whole config is the parent run's config.yaml. Runs are addressed by id through
``MlflowClient`` (no global active-run state), so a resumed ``scenecl run`` reattaches to its
parent run.

The default store is ``sqlite:///<runs_dir>/mlflow.db``; open it with
``mlflow ui --backend-store-uri sqlite:///runs/mlflow.db``.
"""

from __future__ import annotations

import contextlib
import os
import sqlite3
import time
import urllib.error
import urllib.request
from pathlib import Path
from urllib.parse import urlparse

import scenecl
from scenecl.benchmark.errors import DiskFullError, UserError
from scenecl.benchmark.files import DISK_FULL, file_lock
from scenecl.benchmark.home import project_path
from scenecl.benchmark.runtime.interrupts import deferred_interrupts
from scenecl.benchmark.tracking.code_version import git_commit

RUN_NAME_TAG = "scenecl.run_name"
JOB_TAG = "scenecl.job"
KIND_TAG = "scenecl.kind"  # parent | job | pretrain
PRETRAIN_RUN_TAG = "scenecl.pretrain_run_id"
EXPERIMENT = "scenecl"
# The experiment's kind, as MLflow's kind selector sets it. MLflow 3.18's UI opens the view of
# the page's workflowType instead (the link of :mod:`scenecl.benchmark.tracking.view` sets it)
EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}


def default_tracking_uri(runs_dir: str | Path) -> str:
    """The project's one store: a SQLite file next to the runs (the config's ``runs_dir``)."""
    return f"sqlite:///{project_path(runs_dir).resolve() / 'mlflow.db'}"


def tracking_uri(cfg, override: str | None = None) -> str:
    return override or cfg.tracking.uri or default_tracking_uri(cfg.runs_dir)


class TrackingError(UserError):
    """The tracking store failed (after retries); finished jobs are kept."""


SCHEMES = ("http", "https", "sqlite", "file", "postgresql", "mysql", "mssql", "databricks")
RETRIES = 3  # attempts of each tracking call before giving up
RETRY_WAIT_S = 1.0  # doubled after every failed attempt
WAIT_S = 30.0  # the default bound on one call, its retries included (executor.wait_timeout_s)


def _check_local_store(uri: str, path: Path) -> None:
    """A SQLite or file store must be creatable where the URI points."""
    folder = path if uri.startswith("file:") else path.parent
    existing = next((p for p in (folder, *folder.parents) if p.exists()), None)
    if existing is not None and not existing.is_dir():
        raise UserError(f"tracking URI {uri}: {existing} is a file, not a folder; point "
                        "--tracking-uri (or tracking.uri) elsewhere")
    if existing is not None and not os.access(existing, os.W_OK | os.X_OK):
        raise UserError(f"tracking URI {uri}: {existing} is not writable; point --tracking-uri "
                        "(or tracking.uri) to a writable location")


def check_reachable(uri: str, timeout: float = 5.0) -> None:
    """Fail fast, before any work starts, if the tracking URI cannot work: an unknown scheme, a
    local store that cannot be created, an HTTP server that does not answer."""
    parsed = urlparse(uri)
    if parsed.scheme not in SCHEMES:
        raise UserError(
            f"tracking URI {uri!r}: unknown scheme {parsed.scheme or '(none)'!r}; use "
            "sqlite:///path/mlflow.db, http://host:port (an `mlflow server`) or file:///path"
        )
    if parsed.scheme in ("sqlite", "file"):
        _check_local_store(uri, Path(urlparse(uri).path))
        return
    if parsed.scheme not in ("http", "https"):
        return
    url = uri.rstrip("/") + "/health"
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            if r.status >= 400:
                raise urllib.error.HTTPError(url, r.status, "bad status", r.headers, None)
    except (TimeoutError, urllib.error.URLError, OSError, ValueError) as e:
        reason = getattr(e, "reason", e)
        raise UserError(
            f"cannot reach the MLflow tracking server at {uri} ({reason}). Start it "
            "(e.g. `mlflow server --port 5000`), fix --tracking-uri, or leave it out to log "
            "to the project's SQLite store (runs/mlflow.db)"
        ) from None


def sqlite_path(uri: str) -> Path | None:
    """The database file of a ``sqlite:///`` URI (None for other stores)."""
    return Path(uri.split(":///", 1)[1].split("?")[0]) if uri.startswith("sqlite:///") else None


class StoreError(UserError):
    """A local tracking store that this MLflow cannot use: damaged, another program's database,
    or of another MLflow version. The job records keep the results: a rerun logs them again."""


def _unusable_store(path: Path, problem: str, fix: str = "") -> StoreError:
    return StoreError(
        f"tracking store {path} {problem}: {fix}move it aside (mv {path} {path}.old) and rerun "
        "the same command, which logs the finished jobs to a fresh store, or point "
        "--tracking-uri (or tracking.uri) elsewhere")


def check_sqlite_store(path: Path) -> None:
    """A :class:`StoreError` unless ``path`` is new, empty, or an intact MLflow store of this
    MLflow's schema."""
    if not path.is_file() or path.stat().st_size == 0:
        return
    try:
        # read-write, so that SQLite can roll back the journal a killed writer left; a store
        # another run is writing is waited for as MLflow would
        with contextlib.closing(sqlite3.connect(path, timeout=WAIT_S)) as db:
            tables = {r[0] for r in db.execute("SELECT name FROM sqlite_master WHERE type = "
                                               "'table'")}
            check = db.execute("PRAGMA quick_check").fetchone()[0]
            version = (db.execute("SELECT version_num FROM alembic_version").fetchone()
                       if "alembic_version" in tables else None)
    except sqlite3.OperationalError as e:
        if not any(w in str(e) for w in ("malformed", "not a database")):
            return  # busy, locked or read-only: not damage; MLflow says what it is
        raise _unusable_store(path, f"is damaged or not a database ({e})") from None
    except sqlite3.DatabaseError as e:  # not a database, or torn where its header is
        raise _unusable_store(path, f"is damaged or not a database ({e})") from None
    if check != "ok":
        raise _unusable_store(path, f"is damaged (SQLite's check: {check[:100]})")
    if tables and ("experiments" not in tables or version is None):
        raise _unusable_store(path, "is another program's database, not an MLflow store "
                              f"(its tables: {', '.join(sorted(tables)[:5])})")
    if version is None:  # a database without tables yet: MLflow makes them
        return
    import mlflow
    import mlflow.store
    from alembic.script import ScriptDirectory
    from alembic.util import CommandError

    migrations = ScriptDirectory(str(Path(mlflow.store.__file__).parent / "db_migrations"))
    if version[0] == migrations.get_current_head():
        return
    try:
        migrations.get_revision(version[0])
    except CommandError:
        raise _unusable_store(path, f"was made by a newer MLflow (schema {version[0]}; this "
                              f"is MLflow {mlflow.__version__})", "upgrade MLflow, or ") from None
    raise _unusable_store(path, f"was made by an older MLflow (schema {version[0]})",
                          f"upgrade it with `mlflow db upgrade sqlite:///{path}` (after a "
                          "backup), or ")


def client(uri: str, wait_s: float = WAIT_S):
    """An ``MlflowClient`` of ``uri`` whose calls, retried by :func:`retried`, end within about
    ``wait_s`` seconds. A local SQLite store is checked first, and made (its tables) by one
    process at a time: runs started together would race to create them."""
    # Fail in bounded time instead of MLflow's default minutes of retries against a dead server.
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "0")
    sleeps = RETRY_WAIT_S * (2 ** (RETRIES - 1) - 1)  # between the attempts
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT",
                          f"{max(1.0, (wait_s - sleeps) / RETRIES):g}")
    from mlflow.tracking import MlflowClient

    path = sqlite_path(uri)
    if path is None:
        return MlflowClient(tracking_uri=uri)
    with file_lock(path):
        check_sqlite_store(path)
        try:
            return MlflowClient(tracking_uri=uri)
        except Exception as e:  # noqa: BLE001 - whatever the store's layers raise: one line
            if _full_disk(uri, e):
                raise DiskFullError(path) from None
            raise _unusable_store(path, f"cannot be opened ({_first_line(e)})") from None


def flatten_params(d: dict, prefix: str = "") -> dict[str, str]:
    """Nested config → MLflow params ``{"adapt.epochs": "10", ...}`` (values cut to 500 chars)."""
    out: dict[str, str] = {}
    for k, v in d.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and v:
            out.update(flatten_params(v, key + "."))
        else:
            out[key] = str(v)[:500]
    return out


def local_artifacts(uri: str, runs_dir: str | Path) -> Path | None:
    """Where a local store keeps artifacts (beside it, not in the working directory)."""
    if uri.startswith(("http://", "https://")):
        return None
    return project_path(runs_dir) / "mlartifacts"


def experiment_id(client, name: str, artifacts: str | Path | None = None) -> str:
    """The experiment's id, created if missing (in the classic ML view). ``artifacts``: where a
    new experiment stores artifacts (default: MLflow's)."""
    exp = client.get_experiment_by_name(name)
    if exp is not None:
        return exp.experiment_id
    from mlflow.exceptions import MlflowException

    location = Path(artifacts).resolve().as_uri() if artifacts else None
    try:
        return client.create_experiment(name, location, tags=EXPERIMENT_KIND)
    except MlflowException as e:
        if e.error_code != "RESOURCE_ALREADY_EXISTS":
            raise
        return client.get_experiment_by_name(name).experiment_id  # a run beside this one made it


def source_tags(entry_point: str) -> dict[str, str]:
    """``mlflow.source.*`` tags and the code version of this process."""

    commit, dirty = git_commit()
    tags = {"mlflow.source.name": entry_point, "mlflow.source.type": "LOCAL",
            "scenecl.version": scenecl.__version__}
    if commit:
        tags |= {"mlflow.source.git.commit": commit, "scenecl.git_dirty": str(dirty).lower()}
    return tags


def log_params(client, run_id: str, params: dict) -> None:
    """Log a nested config as params, in batches of 100 (MLflow's cap)."""
    from mlflow.entities import Param

    items = [Param(k, v) for k, v in flatten_params(params).items()]
    for i in range(0, len(items), 100):
        client.log_batch(run_id, params=items[i : i + 100])


def log_metrics(client, run_id: str, metrics: dict[str, float], step: int = 0) -> None:
    from mlflow.entities import Metric

    ts = int(time.time() * 1000)
    batch = [Metric(_metric_key(k), float(v), ts, step) for k, v in metrics.items()]
    if batch:
        client.log_batch(run_id, metrics=batch)


def _metric_key(name: str) -> str:
    # MLflow keys: alphanumerics, _ - . space : and /
    return "".join(c if c.isalnum() or c in "_-. :/" else "_" for c in name)


def measurement_metrics(measurements, job_scene: str) -> list[tuple[dict[str, float], int]]:
    """(metrics, step) batches of measurements: ``<stream>/<prefix><metric>``, with the scene
    in the key when it is not the job's (``test/scene0001/accuracy``: the sequential matrix).
    Labellings (pseudo-labels, the labelling network on the adaptation frames) are logged at
    the step of their labelling round, networks at their step in the sequential protocol (0
    otherwise): :attr:`Measurement.tracking_step`."""
    out = []
    for m in measurements:
        stream = m.stream if m.eval_scene in (job_scene, "pretrain") else \
            f"{m.stream}/{m.eval_scene}"
        out.append(({f"{stream}/{k}": v for k, v in m.metrics.items()}, m.tracking_step))
    return out


def _first_line(e: BaseException) -> str:
    return str(e).strip().splitlines()[0][:200] if str(e).strip() else type(e).__name__


def _full_disk(uri: str, e: BaseException) -> str | None:
    """Where the disk is full, if that is why a call to the store at ``uri`` failed: the file
    an OSError names (an artifact's copy), or a SQLite store's database."""
    if isinstance(e, OSError) and e.errno in DISK_FULL:
        return e.filename or "MLflow's artifact folder"
    if "database or disk is full" in str(e):
        return str(sqlite_path(uri) or uri)
    return None


def retried(uri: str, what: str, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, a call to the store at ``uri``, tried :data:`RETRIES` times; then
    a :class:`TrackingError` says which server failed at ``what``. A full disk is not retried."""
    wait = RETRY_WAIT_S
    for attempt in range(RETRIES):
        try:
            with deferred_interrupts():  # a stop inside the store's client could be lost
                return fn(*args, **kwargs)
        except Exception as e:  # noqa: BLE001 - any store failure: retried, then reported
            if full := _full_disk(uri, e):
                raise TrackingError(f"MLflow tracking failed to {what}: "
                                    f"{DiskFullError(full)}") from None
            if attempt == RETRIES - 1:
                raise TrackingError(
                    f"MLflow tracking at {uri} failed to {what} ({_first_line(e)}); the "
                    "finished work is saved: rerun the same command to resume"
                ) from None
            time.sleep(wait)
            wait *= 2


class Tracker:
    """The MLflow side of one ``scenecl run``: its parent run and the nested runs of its jobs.

    Every call is retried :data:`RETRIES` times; then a :class:`TrackingError` says which server
    failed at what (the run's job records keep everything: a rerun logs what is missing)."""

    def __init__(self, uri: str, run_name: str, experiment: str | None = None,
                 artifacts: str | Path | None = None, wait_s: float = WAIT_S):
        self.uri = uri
        self.client = client(uri, wait_s)
        self.run_name = run_name
        self.experiment_id = self._retry("open the experiment", experiment_id, self.client,
                                         experiment or EXPERIMENT, artifacts)
        self.parent_id = self._retry("find or create the run", self._parent)

    def _retry(self, what: str, fn, *args, **kwargs):
        return retried(self.uri, what, fn, *args, **kwargs)

    def _search(self, filter_string: str):
        scoped = f"tags.`{RUN_NAME_TAG}` = '{self.run_name}' and {filter_string}"
        return self.client.search_runs([self.experiment_id], scoped, max_results=1000)

    def retire(self, new_name: str) -> int:
        """Rename this run's MLflow runs (``--force`` keeps them under ``new_name``); the next
        parent run of this name is a new one. Returns how many were renamed."""
        def rename():
            runs = self.client.search_runs(
                [self.experiment_id], f"tags.`{RUN_NAME_TAG}` = '{self.run_name}'",
                max_results=50_000)
            for r in runs:
                self.client.set_tag(r.info.run_id, RUN_NAME_TAG, new_name)
            return len(runs)

        n = self._retry("rename the earlier runs", rename)
        self.parent_id = self._retry("create the run", self._parent)
        return n

    def _parent(self) -> str:
        found = self._search(f"tags.`{KIND_TAG}` = 'parent'")
        if found:
            run_id = found[0].info.run_id
            self.client.update_run(run_id, status="RUNNING")
            return run_id
        run = self.client.create_run(
            self.experiment_id, run_name=self.run_name,
            tags={RUN_NAME_TAG: self.run_name, KIND_TAG: "parent", **source_tags("scenecl run")},
        )  # fmt: skip
        return run.info.run_id

    def log_config(self, path: str | Path) -> None:
        """The run's whole config, a file on the parent run (the jobs' params are only what
        tells them apart: :meth:`Runner.run_params`); a resumed run logs the same file."""
        self.log_artifact(self.parent_id, path)

    def link_pretraining(self, pretrain_run_ids: list[str]) -> None:
        """Tag the parent run with its networks' pre-training runs (comma-separated, by seed)."""
        if pretrain_run_ids:
            self._retry("tag the run", self.client.set_tag, self.parent_id, PRETRAIN_RUN_TAG,
                        ",".join(pretrain_run_ids))

    def start_run(self, name: str, tags: dict[str, str], parent: str | None = None,
                  params: dict | None = None) -> str:
        """A nested run (under ``parent``, default the run's parent). A run of the same name left
        RUNNING by a killed process is marked KILLED."""
        def start():
            for old in self._search(f"tags.`{JOB_TAG}` = '{name}'"):
                if old.info.status == "RUNNING":
                    self.client.set_terminated(old.info.run_id, status="KILLED")
            run = self.client.create_run(
                self.experiment_id, run_name=name,
                tags={"mlflow.parentRunId": parent or self.parent_id,
                      RUN_NAME_TAG: self.run_name, JOB_TAG: name, KIND_TAG: "job",
                      **source_tags("scenecl run"), **tags},
            )  # fmt: skip
            if params:
                log_params(self.client, run.info.run_id, params)
            return run.info.run_id

        return self._retry(f"start the run of {name}", start)

    def log_metrics(self, run_id: str, metrics: dict[str, float], step: int = 0) -> None:
        self._retry("log metrics", log_metrics, self.client, run_id, metrics, step)

    def log_artifact(self, run_id: str, path: str | Path, subdir: str | None = None) -> None:
        self._retry(f"log {Path(path).name}", self.client.log_artifact, run_id, str(path), subdir)

    def log_artifacts(self, run_id: str, folder: str | Path, subdir: str | None = None) -> None:
        self._retry(f"log {folder}", self.client.log_artifacts, run_id, str(folder), subdir)

    def end_run(self, run_id: str, status: str = "FINISHED") -> None:
        self._retry("close a run", self.client.set_terminated, run_id, status=status)

    def tag_run(self, run_id: str, **tags: str) -> None:
        """``scenecl.*`` tags on a run: where its job ran (``node``), what went wrong
        (``error``)."""
        for k, v in tags.items():
            self._retry("tag the run", self.client.set_tag, run_id, f"scenecl.{k}", v[:5000])

    def fail_run(self, run_id: str, status: str, **tags: str) -> None:
        """End a job's run that did not finish, with what went wrong as ``scenecl.*`` tags
        (``error``, ``node``)."""
        self.tag_run(run_id, **tags)
        self.end_run(run_id, status)

    def end(self, status: str = "FINISHED") -> None:
        self.end_run(self.parent_id, status)

    def stop_all(self, status: str) -> None:
        """A stopped run: its parent and every nested run still RUNNING get ``status``
        (an interrupt may come between any two calls of a job's logging)."""
        def stop():
            for r in self._search("attributes.status = 'RUNNING'"):
                self.client.set_terminated(r.info.run_id, status=status)
            self.client.set_terminated(self.parent_id, status=status)

        self._retry("mark the runs " + status, stop)


def make_avalanche_logger(tracker: Tracker, run_id: str):
    """An Avalanche logger for ``EvaluationPlugin(..., loggers=[...])``: every scalar metric the
    evaluator emits (loss per epoch, accuracy/mIoU per experience and stream) goes to the job's
    MLflow run, with Avalanche's x-axis (iteration/epoch/experience counter) as the step."""
    from avalanche.logging import BaseLogger

    class MLflowLogger(BaseLogger):
        def log_single_metric(self, name, value, x_plot) -> None:
            if isinstance(value, (int, float)) and not isinstance(value, bool):
                tracker.log_metrics(run_id, {name: value}, step=int(x_plot))

    return MLflowLogger()
