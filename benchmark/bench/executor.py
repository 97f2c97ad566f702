"""``scenecl bench executor``: the job grid one job at a time, with the local executor's workers
and with Ray, side by side.

On the config's grid (default: the smoke preset), after one untimed local run that fills the
frame and pseudo-label caches (and pre-trains if needed), three executors each run the whole grid
into fresh folders, interleaved (the order turns each repeat); figures are the best of the
repeats: ``serial``, one job at a time in this process with every core as its threads;
``local``, one worker process per core (``cpus_per_job: 1``, the default); ``ray``, one Ray
worker per core on a Ray instance started here once. ``local`` and ``ray`` compute the same
numbers (the same threads per job); ``serial`` others. The per-job overhead is the round trip of an
empty task that receives a real job's arguments (its config, inputs, outputs and tags) on warm
workers: task start latency plus shipping the inputs.
"""

from __future__ import annotations

import json
import logging
import os
import statistics
import tempfile
import time
from pathlib import Path

import torch

from scenecl.benchmark.config import load_config
from scenecl.benchmark.executors.ray import import_ray
from scenecl.benchmark.executors.worker import WORKER_ENV
from scenecl.benchmark.pipeline.prepare import prepare_run
from scenecl.benchmark.runs.runner import Runner
from scenecl.benchmark.tracking.provenance import machine
from scenecl.benchmark.tracking.tracker import default_tracking_uri
from scenecl.strategies.registry import resolve_all

OVERHEAD_CALLS = 20


def _noop(*args) -> None:
    return None


def run(args) -> int:

    ray = import_ray()
    config = getattr(args, "config", None) or "smoke"
    overrides = list(getattr(args, "overrides", None) or [])
    repeats = max(1, getattr(args, "repeats", None) or 2)
    load_before = os.getloadavg()[0]
    cores = len(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory(prefix="scenecl-bench-executor-") as tmp:
        def grid(kind: str, tag: str) -> tuple[float, Runner]:
            how = (["executor.kind=local", "executor.workers=1", f"executor.cpus_per_job={cores}"]
                   if kind == "serial" else [f"executor.kind={kind}", f"executor.workers={cores}",
                                             "executor.cpus_per_job=1"])
            cfg = load_config(config, [*overrides, f"runs_dir={tmp}/{tag}/runs",
                                       f"results_dir={tmp}/{tag}/results", *how])
            runner = Runner(cfg, cfg.name, default_tracking_uri(cfg.runs_dir), resolve_all(cfg))
            t0 = time.perf_counter()
            runner.run()
            return time.perf_counter() - t0, runner

        prepare_run(load_config(config, overrides))
        _, warm = grid("local", "warmup")
        t0 = time.perf_counter()
        ray.init(address="local", num_cpus=cores, runtime_env={"env_vars": WORKER_ENV},
                 logging_level=logging.WARNING)
        ray_start = time.perf_counter() - t0
        try:
            kinds = ("serial", "local", "ray")
            walls: dict[str, list[float]] = {k: [] for k in kinds}
            for i in range(repeats):
                order = kinds[i % 3:] + kinds[:i % 3]
                for kind in order:
                    walls[kind].append(grid(kind, f"{kind}{i}")[0])
            overhead = _task_overhead(ray, warm)
        finally:
            ray.shutdown()
    serial, local, ray_wall = (min(walls[k]) for k in ("serial", "local", "ray"))
    result = {
        "serial_wall_s": round(serial, 2),
        "local_wall_s": round(local, 2),
        "ray_wall_s": round(ray_wall, 2),
        "local_speedup": round(serial / local, 3),  # workers side by side vs one at a time
        "ray_ratio": round(ray_wall / local, 3),  # Ray's cost over the same workers here
        "task_overhead_s": round(overhead, 4),
        "ray_start_s": round(ray_start, 2),
        # the first Ray grid: its workers start, import and load the frames (once per run)
        "ray_cold_wall_s": round(walls["ray"][0], 2),
        "jobs": len(warm.jobs),
        "repeats": repeats,
        "walls_s": {k: [round(v, 2) for v in vs] for k, vs in walls.items()},
        "workers": cores,
        "config": str(config),
        "ray": ray.__version__,
        "cpu": machine(torch.device("cpu"))["cpu"],
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }
    print(f"executor benchmark: {result['jobs']} jobs of {config}, {cores} cores, best of "
          f"{repeats}, load average {result['load_average_1min'][0]}")
    print(f"  one job at a time         {serial:8.1f} s   ({cores} threads)")
    print(f"  local, a worker per core  {local:8.1f} s   speed-up {result['local_speedup']:.2f}x")
    print(f"  Ray, a worker per core    {ray_wall:8.1f} s   ratio {result['ray_ratio']:.2f}x  "
          "(target <= 1.2x)")
    print(f"  per-job task overhead     {overhead:8.3f} s   (target <= 2 s)")
    print(f"  Ray, first grid (cold)    {walls['ray'][0]:8.1f} s   (fresh workers)")
    print(f"  Ray start                 {ray_start:8.1f} s   (once per run, not in the walls)")
    if getattr(args, "json", None):
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
    return 0


def _task_overhead(ray, runner) -> float:
    """Median round trip of an empty task given a real job's arguments, on warm workers."""
    job = next(j for j in runner.jobs if not j.is_reference)
    task = ray.remote(_noop).options(num_cpus=1)
    args = (runner.cfg, os.getcwd(), runner.run_name, runner.tracking_uri, job,
            runner.inputs(job), runner.outputs(job), runner.job_tags(job),
            runner.run_params(runner.job_tags(job)), [str(runner.pretrained(job.seed))])
    ray.get([task.remote() for _ in range(4)])  # start the workers
    times = []
    for _ in range(OVERHEAD_CALLS):
        t0 = time.perf_counter()
        ray.get(task.remote(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)
