"""The Ray executor (``scenecl run --executor ray``): jobs as Ray tasks on a cluster.

Pre-training (with the data and splits) is the first task; then each job is a task, submitted
once the job it starts from has finished, that Ray places on whichever node has the resources
(``executor.cpus_per_job``, ``gpus_per_job``: Ray sets ``CUDA_VISIBLE_DEVICES`` and
``device: auto`` picks the worker's GPU). Only files are shared between jobs, so every node
must see the run's storage (:func:`check_storage`). Ray does not retry a task itself: a worker
that died comes back :class:`~.base.WorkerLost`, and the runner runs the job again as on every
executor. A job runs in the driver's working directory and resolves the config's relative
paths against the driver's project home (its workers get ``SCENECL_HOME``).
"""

from __future__ import annotations

import logging
import os
import secrets
import signal
import socket
import threading
from pathlib import Path
from types import ModuleType
from typing import TYPE_CHECKING, Any
from urllib.parse import urlparse

from scenecl.benchmark.config import Config
from scenecl.benchmark.errors import DiskFullError, JobFailedError, UserError
from scenecl.benchmark.executors.base import Finished, JobError, JobTask, Outcome, WorkerLost
from scenecl.benchmark.executors.worker import WORKER_ENV, execute, worker_state
from scenecl.benchmark.files import HOST
from scenecl.benchmark.home import HOME_ENV, project_home, project_path
from scenecl.benchmark.pipeline.job import Job, JobResult
from scenecl.benchmark.pipeline.prepare import prepare_run, timed
from scenecl.benchmark.runtime.device import configure_threads, resolve_device
from scenecl.benchmark.tracking.provenance import machine

if TYPE_CHECKING:
    from ray import ObjectRef

log = logging.getLogger(__name__)

INSTALL = "pip install 'scenecl[ray]' (`make setup` installs it)"
STORAGE_CHECK = ".scenecl-storage-check"


def check_address(address: str | None, timeout: float) -> None:
    """Fail within ``timeout`` seconds, before any work, if nothing listens at a Ray cluster's
    ``HOST:PORT`` (or ``ray://HOST:PORT``): Ray itself retries for minutes."""
    if address is None or address in ("auto", "local"):
        return
    host, _, port = address.removeprefix("ray://").rpartition(":")
    if not port.isdigit():
        raise UserError(f"--ray-address {address!r}: expected auto or HOST:PORT (e.g. "
                        "127.0.0.1:6379, what `ray start --head` prints)")
    try:
        socket.create_connection((host or "127.0.0.1", int(port)), timeout=timeout).close()
    except OSError as e:
        reason = "no answer" if isinstance(e, TimeoutError) else e.strerror or e
        raise UserError(
            f"cannot reach the Ray cluster at {address} ({reason} within {timeout:g} s): start "
            f"it with `ray start --head --port={port}` on {host or 'this machine'}, or fix "
            "--ray-address (executor.address); executor.wait_timeout_s sets the wait") from None


def import_ray() -> ModuleType:
    try:
        import ray
    except ImportError:
        raise UserError(f"--executor ray needs Ray, which is not installed: {INSTALL}") from None
    return ray


# -- on a worker -------------------------------------------------------------------------------
def _enter(project: str, cfg: Config) -> str:
    """Run in the driver's working directory, with the job's threads; returns the node name."""
    import ray

    try:
        os.chdir(project)
    except OSError:
        raise UserError(f"node {HOST} cannot enter the run's working directory {project}: it "
                        "must be on a file system every node mounts at the same path") from None
    configure_threads(cfg.executor.cpus_per_job)
    return f"{HOST} ({ray.get_runtime_context().get_node_id()[:8]})"


def prepare_task(cfg: Config, project: str) -> list[str]:
    """The data, splits and pre-trained networks (:func:`~scenecl.benchmark.pipeline.prepare.
    prepare_run`)."""
    _enter(project, cfg)
    return [str(p) for p in prepare_run(cfg)]


def job_task(task: JobTask, project: str) -> tuple[str, JobResult]:
    """Run one job into the MLflow run the driver opened; returns the node and the result."""
    node = _enter(project, task.cfg)
    return node, execute(task, node, *worker_state(task.cfg, task.run_name, task.tracking_uri))


def machine_task(cfg: Config, project: str) -> dict:
    """On one node: its machine as a job's worker sees it (threads, device) for provenance."""
    _enter(project, cfg)
    return machine(resolve_device(cfg.device))


def storage_task(roots: list[str], token: str, node_id: str) -> list[str]:
    """On one node: write ``token`` under each storage root; returns the files written."""
    written = []
    for root in roots:
        path = Path(root) / STORAGE_CHECK / f"{node_id}.token"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(token)
        written.append(str(path))
    return written


# -- on the driver -----------------------------------------------------------------------------
def storage_roots(cfg: Config, run_name: str) -> list[Path]:
    """What every node reads and writes: the run's folder, the caches, the data (its parent
    while a synthetic data set is still to be generated)."""
    data = project_path(cfg.data.root)
    return [project_path(cfg.runs_dir) / run_name, project_path(cfg.data.cache_dir),
            data if data.exists() else data.parent]


def pinned(nodes: list[dict]) -> dict:
    """A scheduling strategy per node ID that runs a task there and nowhere else."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    return {n["NodeID"]: NodeAffinitySchedulingStrategy(n["NodeID"], soft=False) for n in nodes}


def check_storage(ray: ModuleType, nodes: list[dict], roots: list[Path]) -> None:
    """A task on each node writes a token under every root; the driver must read each back."""
    for root in roots:
        root.mkdir(parents=True, exist_ok=True)
    token = secrets.token_hex(8)
    task = ray.remote(storage_task)
    paths = [str(r.resolve()) for r in roots]
    pin = pinned(nodes)
    refs = [task.options(num_cpus=0, scheduling_strategy=pin[i]).remote(paths, token, i)
            for i in pin]
    written = dict(zip(pin, ray.get(refs, timeout=120), strict=True))
    try:
        for n in nodes:
            for root, path in zip(roots, written[n["NodeID"]], strict=True):
                seen = Path(path).read_text() if Path(path).is_file() else None
                if seen != token:
                    raise UserError(
                        f"storage root {root.resolve()} is not shared: node "
                        f"{n['NodeManagerAddress']} wrote {path}, which the driver on {HOST} "
                        "cannot read. Every node must see runs_dir, data.root and "
                        "data.cache_dir at the same path (a shared file system: NFS, Lustre, "
                        "...); see README, 'On a cluster'")
    finally:
        for root in roots:
            for f in (root / STORAGE_CHECK).glob("*.token"):
                f.unlink(missing_ok=True)


def check_tracking(uri: str, nodes: list[dict]) -> None:
    """Workers on several machines cannot share a local (SQLite or file) store."""
    if len(nodes) > 1 and urlparse(uri).scheme in ("sqlite", "file", ""):
        raise UserError(
            f"the Ray cluster has {len(nodes)} nodes, and tracking store {uri} is local to one "
            "machine. Start an MLflow server on the shared storage, e.g. `mlflow server --host "
            "0.0.0.0 --port 5000 --backend-store-uri sqlite:///<shared>/mlflow.db "
            "--artifacts-destination <shared>/mlartifacts`, and pass --tracking-uri "
            "http://<that host>:5000")


class RayExecutor:
    """Runs jobs as Ray tasks on the cluster at ``executor.address`` (or a new one here)."""

    label, names_nodes = " (ray)", True

    def __init__(self, cfg: Config, run_name: str, tracking_uri: str):
        self.cfg = cfg
        self.run_name = run_name
        self.tracking_uri = tracking_uri
        self.ray = import_ray()
        self.owns_connection = False
        self.project = os.getcwd()
        self.slots = 0
        self._nodes: list[dict] = []
        self.running: dict = {}  # ObjectRef -> Job

    def connect(self) -> list[dict]:
        """Join (or start) the cluster; returns its live nodes."""
        ray, ex = self.ray, self.cfg.executor
        if not ray.is_initialized():
            self.owns_connection = True
            on_term = signal.getsignal(signal.SIGTERM)
            try:
                # "local": a new instance here, never one that `ray start` left on this machine
                env = {**WORKER_ENV, HOME_ENV: str(project_home())}
                ctx = ray.init(address=ex.address or "local", runtime_env={"env_vars": env},
                               logging_level=logging.WARNING)
            except (ConnectionError, RuntimeError, ValueError) as e:
                if isinstance(e, getattr(ray.exceptions, "AuthenticationError", ())):
                    raise UserError(
                        f"the Ray cluster at {ex.address} wants its token: copy the output of "
                        "`ray get-auth-token` on its head node to ~/.ray/auth_token here, or "
                        "export RAY_AUTH_TOKEN=<token>") from None
                raise UserError(f"cannot reach the Ray cluster at {ex.address} ({e}); start it "
                                "with `ray start --head` or fix --ray-address") from None
            if callable(on_term) and threading.current_thread() is threading.main_thread():
                signal.signal(signal.SIGTERM, on_term)  # Ray's core replaced the clean stop
            if ctx.dashboard_url:
                print(f"Ray dashboard: http://{ctx.dashboard_url}", flush=True)
        nodes = [n for n in ray.nodes() if n["Alive"]]
        print(f"Ray cluster: {len(nodes)} node(s), {ray.cluster_resources().get('CPU', 0):g} "
              f"CPUs, {ray.cluster_resources().get('GPU', 0):g} GPUs", flush=True)
        return nodes

    def __enter__(self) -> RayExecutor:
        try:
            self._start()
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        if self.owns_connection:
            self.ray.shutdown()
            self.owns_connection = False

    def _start(self) -> None:
        """Connect, check that the cluster can run the jobs, and find its slots."""
        ray, ex = self.ray, self.cfg.executor
        nodes = self.connect()
        check_tracking(self.tracking_uri, nodes)
        check_storage(ray, nodes, storage_roots(self.cfg, self.run_name))
        need = {"CPU": ex.cpus_per_job, "GPU": ex.gpus_per_job}
        biggest = {k: max(n["Resources"].get(k, 0) for n in nodes) for k in need}
        if any(need[k] > biggest[k] for k in need):
            raise UserError(f"no Ray node has {need} for a job (the largest has {biggest}): "
                            "lower executor.cpus_per_job / gpus_per_job")
        fit = [n for n in nodes if all(n["Resources"].get(k, 0) >= need[k] for k in need)]
        # jobs submitted beyond these would wait in Ray's queue with their MLflow runs open
        self.slots = sum(int(min(n["Resources"].get(k, 0) // v for k, v in need.items() if v))
                         for n in fit)
        task = ray.remote(machine_task)
        self._nodes = ray.get([task.options(scheduling_strategy=s, **self._resources()).remote(
            self.cfg, self.project) for s in pinned(fit).values()], timeout=120)

    def _resources(self) -> dict:
        ex = self.cfg.executor
        return {"num_cpus": ex.cpus_per_job, "num_gpus": ex.gpus_per_job}

    def prepare(self, seconds: dict[str, float]) -> list[Path]:
        ref = self.ray.remote(prepare_task).options(
            name="prepare", max_retries=self.cfg.executor.max_retries,
            **self._resources()).remote(self.cfg, self.project)
        self.running[ref] = None
        try:
            with timed(seconds, "data and pre-training"):
                return [Path(p) for p in self._get(ref, "prepare")]
        except WorkerLostError as e:
            raise JobFailedError(f"the data and pre-training task: {e.lost.error}; rerun the "
                                 "same command") from None
        except JobError as e:
            raise JobFailedError(f"{e}; fix the cause and rerun the same command",
                                 e.trace) from None
        finally:
            self.running.pop(ref, None)

    def nodes(self) -> list[dict]:
        return self._nodes

    def submit(self, task: JobTask) -> None:
        ref = self.ray.remote(job_task).options(
            name=task.job.id, max_retries=0, **self._resources()).remote(task, self.project)
        self.running[ref] = task.job

    def collect(self) -> list[tuple[Job, Outcome]]:
        ready, _ = self.ray.wait(list(self.running), num_returns=1)
        job = self.running.pop(ready[0])
        try:
            node, result = self._get(ready[0], job.id)
        except (JobError, DiskFullError, WorkerLostError) as e:
            return [(job, e.lost if isinstance(e, WorkerLostError) else e)]
        return [(job, Finished(result, node))]

    def cancel(self) -> None:
        for ref in self.running:
            self.ray.cancel(ref, force=True)
        self.running.clear()

    def _get(self, ref: ObjectRef, what: str) -> Any:
        """A task's value; its JobError or UserError as itself; a task that died as a
        :class:`WorkerLostError`."""
        from ray.exceptions import RayError, RayTaskError

        try:
            return self.ray.get(ref)
        except RayTaskError as e:
            cause = getattr(e, "cause", None)
            if isinstance(cause, (JobError, UserError)):
                raise cause from None
            raise JobError(what, "?", f"{type(cause).__name__ if cause else 'RayTaskError'}: "
                           f"{cause or e}", str(e)) from None
        except RayError as e:  # the worker or its node died
            raise WorkerLostError(WorkerLost("?", f"its Ray worker died ({type(e).__name__}: "
                                             f"{str(e).splitlines()[0]})")) from None


class WorkerLostError(Exception):
    """:meth:`RayExecutor._get`'s way to say that a task's worker died."""

    def __init__(self, lost: WorkerLost):
        super().__init__(lost.error)
        self.lost = lost
