"""The Ray executor (``scenecl run --executor ray``): the plan as a DAG of Ray tasks.

Pre-training (with the data and splits) is the first task; each job is a task that takes the
ObjectRef of the task it starts from (:func:`~scenecl.benchmark.pipeline.job.dependency`) as an
argument, so Ray runs it once that one has finished, on whichever node has the resources
(``executor.cpus_per_job``, ``gpus_per_job``: Ray sets ``CUDA_VISIBLE_DEVICES`` and
``device: auto`` picks the worker's GPU). Only files are shared between jobs, so every node
must see the run's storage (:func:`check_storage`).

The driver keeps every guarantee of the local executor: it alone writes job records,
``metrics.csv`` and the report (:class:`~scenecl.benchmark.runner.Runner`); a job whose worker
process died is run again from its start (``max_retries``); a job that raised is not retried:
its MLflow run is FAILED with the error and the node, and the run stops or goes on
(``on_error``). A job reads the config's relative paths from the driver's working directory.
"""

from __future__ import annotations

import contextlib
import logging
import os
import secrets
import signal
import socket
import threading
from pathlib import Path
from urllib.parse import urlparse

from scenecl.benchmark.config import Config
from scenecl.benchmark.errors import DiskFullError, UserError
from scenecl.benchmark.files import HOST
from scenecl.benchmark.pipeline.job import Job, JobInputs, JobOutputs, JobResult, dependency
from scenecl.benchmark.worker import WORKER_ENV, JobError, job_env, worker_state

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


def import_ray():
    try:
        import ray
    except ImportError:
        raise UserError(f"--executor ray needs Ray, which is not installed: {INSTALL}") from None
    return ray


# -- on a worker -------------------------------------------------------------------------------
def _enter(project: str, cfg: Config) -> str:
    """Run in the driver's working directory, with the job's threads; returns the node name."""
    import ray

    from scenecl.benchmark.device import configure_threads

    try:
        os.chdir(project)
    except OSError:
        raise UserError(f"node {HOST} cannot enter the run's working directory {project}: it "
                        "must be on a file system every node mounts at the same path") from None
    configure_threads(cfg.executor.cpus_per_job)
    return f"{HOST} ({ray.get_runtime_context().get_node_id()[:8]})"


def prepare_task(cfg: Config, project: str) -> list[str]:
    """The data, splits and pre-trained networks (:func:`~scenecl.benchmark.runner.prepare_run`)."""
    from scenecl.benchmark.runner import prepare_run

    _enter(project, cfg)
    return [str(p) for p in prepare_run(cfg)]


def job_task(cfg: Config, project: str, run_name: str, uri: str, job: Job, inputs: JobInputs,
             outputs: JobOutputs, tags: dict, params: dict, pretrained: str, *after: str
             ) -> tuple[str, tuple[str, str, JobResult]]:
    """Run one job in its own MLflow run (``tags`` and ``params`` from the runner's
    ``job_tags`` and ``run_params``); ``pretrained`` and ``after`` (the job it starts from) are
    ObjectRefs, resolved by Ray first. Returns two objects: the job's id, which its
    dependents wait for, and (MLflow run id, node, result), which the driver records."""
    from scenecl.benchmark.pipeline.job import run_job

    node = _enter(project, cfg)
    _, tracker = worker_state(cfg, run_name, uri)
    run_id = tracker.start_run(job.id, tags, params=params)
    tracker.client.set_tag(run_id, "scenecl.node", node)
    env = job_env(cfg, run_name, uri, run_id)
    try:
        result = run_job(cfg, job, inputs, outputs, env)
    except DiskFullError:  # the node's fault, not the job's: the driver says it in one line
        with contextlib.suppress(Exception):
            tracker.fail_run(run_id, "FAILED", error="disk full")
        raise
    except Exception as e:
        failure = JobError.caught(job.id, node, e)
        with contextlib.suppress(Exception):  # a tracking failure: the job's error matters more
            tracker.fail_run(run_id, "FAILED", error=failure.error)
        raise failure from None
    return job.id, (run_id, node, result)


def machine_task(cfg: Config, project: str) -> dict:
    """On one node: its machine as a job's worker sees it (threads, device) for provenance."""
    from scenecl.benchmark.device import resolve_device
    from scenecl.benchmark.provenance import machine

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
    data = Path(cfg.data.root)
    return [Path(cfg.runs_dir) / run_name, Path(cfg.data.cache_dir),
            data if data.exists() else data.parent]


def pinned(nodes: list[dict]) -> dict:
    """A scheduling strategy per node ID that runs a task there and nowhere else."""
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    return {n["NodeID"]: NodeAffinitySchedulingStrategy(n["NodeID"], soft=False) for n in nodes}


def check_storage(ray, nodes: list[dict], roots: list[Path]) -> None:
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
    """Run a :class:`~scenecl.benchmark.runner.Runner`'s jobs as Ray tasks."""

    def __init__(self, runner):
        self.runner = runner
        self.cfg = runner.cfg
        self.ray = import_ray()
        self.owns_connection = False

    def connect(self) -> list[dict]:
        """Join (or start) the cluster; returns its live nodes."""
        ray, ex = self.ray, self.cfg.executor
        if not ray.is_initialized():
            self.owns_connection = True
            on_term = signal.getsignal(signal.SIGTERM)
            try:
                # "local": a new instance here, never one that `ray start` left on this machine
                ctx = ray.init(address=ex.address or "local", runtime_env={"env_vars": WORKER_ENV},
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

    def run(self, todo: list[Job]) -> None:
        try:
            self._run(todo)
        finally:
            if self.owns_connection:
                self.ray.shutdown()

    def _run(self, todo: list[Job]) -> None:
        r, ray, ex = self.runner, self.ray, self.cfg.executor
        nodes = self.connect()
        check_tracking(r.tracking_uri, nodes)
        check_storage(ray, nodes, storage_roots(self.cfg, r.run_name))
        need = {"CPU": ex.cpus_per_job, "GPU": ex.gpus_per_job}
        biggest = {k: max(n["Resources"].get(k, 0) for n in nodes) for k in need}
        if any(need[k] > biggest[k] for k in need):
            raise UserError(f"no Ray node has {need} for a job (the largest has {biggest}): "
                            "lower executor.cpus_per_job / gpus_per_job")
        opts = {"num_cpus": ex.cpus_per_job, "num_gpus": ex.gpus_per_job}
        project = os.getcwd()
        fit = [n for n in nodes if all(n["Resources"].get(k, 0) >= need[k] for k in need)]
        machine = ray.remote(machine_task)
        r.nodes = ray.get([machine.options(scheduling_strategy=s, **opts).remote(
            self.cfg, project) for s in pinned(fit).values()], timeout=120)
        pretrained = ray.remote(prepare_task).options(
            name="prepare", max_retries=ex.max_retries, **opts).remote(self.cfg, project)
        task = ray.remote(job_task)
        opts |= {"max_retries": ex.max_retries, "retry_exceptions": False, "num_returns": 2}
        done: dict[Job, object] = {}  # job → the ref its dependents wait for
        results: dict[Job, object] = {}
        for job in todo:  # plan order: a job's dependency is submitted before it
            prev = dependency(self.cfg, r.specs, job)
            after = [done[prev]] if prev in done else []
            done[job], results[job] = task.options(name=job.id, **opts).remote(
                self.cfg, project, r.run_name, r.tracking_uri, job, r.inputs(job),
                r.outputs(job), r.job_tags(job), r.run_params(r.job_tags(job)), pretrained,
                *after)
        self._collect(pretrained, results)

    def _collect(self, pretrained, refs: dict) -> None:
        """Record each job as it finishes; on a failure stop, or go on (``on_error``)."""
        from scenecl.benchmark.progress import Progress

        r, ray = self.runner, self.ray
        pending = {ref: job for job, ref in refs.items()}
        failed: dict[Job, str] = {}
        deferred: list[Job] = []  # failed through the job they start from: said after that one
        try:
            r.link_pretraining([Path(p) for p in self._get(pretrained, "prepare")])
            with Progress(total=len(refs), desc=f"run {r.run_name} (ray)", unit="job") as bar:
                while pending:
                    ready, _ = ray.wait(list(pending), num_returns=1)
                    job = pending.pop(ready[0])
                    bar.update()
                    if r.after_failure(job, failed):
                        continue
                    try:
                        run_id, node, result = self._get(ready[0], job.id)
                    except JobError as e:
                        if e.job != job.id:  # its input's error, which may come back first
                            deferred.append(job)
                        else:
                            r.job_failed(job, e, failed)
                        continue
                    r.record_job(job, run_id, r.job_tags(job), result)
                    bar.write(f"{job.id}: done on {node}")
            for job in deferred:
                r.after_failure(job, failed)
        except BaseException:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        r.raise_failures(failed)

    def _get(self, ref, what: str):
        """A task's value; its JobError, or a task that died every try, as a JobError."""
        from ray.exceptions import RayError, RayTaskError

        try:
            return self.ray.get(ref)
        except RayTaskError as e:
            cause = getattr(e, "cause", None)
            if isinstance(cause, (JobError, UserError)):
                raise cause from None
            raise JobError(what, "?", f"{type(cause).__name__ if cause else 'RayTaskError'}: "
                           f"{cause or e}", str(e)) from None
        except RayError as e:  # the worker died more often than max_retries allows
            raise JobError(what, "?", f"{type(e).__name__}: {str(e).splitlines()[0]}") from None
