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

import csv
import json
import logging
from pathlib import Path

import yaml

from scenecl.benchmark.config import Config, load_config, save_config
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.files import atomic_open, save_npz_atomic, write_json_atomic
from scenecl.benchmark.pipeline.job import (
    Job,
    JobEnv,
    JobInputs,
    JobOutputs,
    JobResult,
    dependency,
    plan,
    run_job,
)
from scenecl.benchmark.pipeline.measurement import COLUMNS, PRED, Measurement
from scenecl.benchmark.tracking import (
    Tracker,
    check_reachable,
    local_artifacts,
    make_avalanche_logger,
    measurement_metrics,
    tracking_uri,
)
from scenecl.strategies.spec import StrategySpec, resolve_all

log = logging.getLogger(__name__)


def cli(args) -> int:
    cfg = load_config(args.config, args.overrides)
    specs = resolve_all(cfg)  # every strategy and its settings, before any work
    uri = tracking_uri(cfg, args.tracking_uri)
    check_reachable(uri)
    print(f"MLflow tracking: {uri}")
    Runner(cfg, args.run_name or cfg.name, uri, specs, force=args.force).run()
    return 0


def read_record(path: Path) -> dict | None:
    if not path.is_file():
        return None
    return json.loads(path.read_text())


class Runner:
    def __init__(self, cfg: Config, run_name: str, tracking_uri: str,
                 specs: dict[str, StrategySpec] | None = None, force: bool = False):
        self.cfg = cfg
        self.specs = specs if specs is not None else resolve_all(cfg)
        self.run_name = run_name
        self.force = force
        self.run_dir = Path(cfg.runs_dir) / run_name
        self.results_dir = Path(cfg.results_dir) / run_name
        self.tracking_uri = tracking_uri
        self.jobs = plan(cfg, self.specs)
        self._check_same_config()

    # -- bookkeeping ----------------------------------------------------------------------
    def _check_same_config(self) -> None:
        path = self.run_dir / "config.yaml"
        if path.is_file() and not self.force:
            old = yaml.safe_load(path.read_text())
            if old != self.cfg.to_dict():
                raise UserError(
                    f"run {self.run_name!r} in {self.run_dir} was made with another config "
                    f"({path}). Its results are kept: pick another --run-name, or pass --force "
                    "to redo it with this config"
                )
        save_config(self.cfg, path)
        save_config(self.cfg, self.results_dir / "config.yaml")

    def record_path(self, job: Job) -> Path:
        return self.run_dir / "jobs" / f"{job.id}.json"

    def ckpt_path(self, job: Job) -> Path:
        return self.run_dir / "checkpoints" / f"{job.id}.pt"

    def memory_path(self, job: Job) -> Path:
        return self.run_dir / "memory" / f"{job.id}.npz"

    def done(self, job: Job) -> bool:
        """Finished earlier with this config (a record of another config is redone)."""
        if self.force:
            return False
        rec = read_record(self.record_path(job))
        return rec is not None and rec.get("config_hash") == self.cfg.hash()

    # -- the run --------------------------------------------------------------------------
    def run(self) -> Path:
        from tqdm import tqdm

        todo = [j for j in self.jobs if not self.done(j)]
        log.info("run %s: %d jobs, %d to do", self.run_name, len(self.jobs), len(todo))
        if not todo:
            print(f"run {self.run_name}: all {len(self.jobs)} jobs finished earlier "
                  "(--force redoes)")
            path = self.write_metrics()
            self.write_report()
            return path
        env = self._setup()
        try:
            for job in tqdm(todo, desc=f"run {self.run_name}", unit="job"):
                self._run_job(job, env)
        except BaseException:
            self.tracker.end("KILLED")
            raise
        path = self.write_metrics()
        parent = self.tracker.parent_id
        for name in ("metrics.csv", "sequential.csv", "config.yaml"):
            if (self.results_dir / name).is_file():
                self.tracker.log_artifact(parent, self.results_dir / name)
        if (self.run_dir / "figures_data").is_dir():  # lets `scenecl report --tracking-uri` draw
            self.tracker.client.log_artifacts(parent, str(self.run_dir / "figures_data"),
                                              "figures_data")
        for f in self.write_report():
            self.tracker.log_artifact(parent, f, "report")
        self.tracker.end()
        return path

    def write_report(self) -> list[Path]:
        """Tables, statistics and figures of the run into results/<run> (``scenecl report``)."""
        from scenecl.benchmark.report import write_report
        from scenecl.benchmark.report.sources import from_results

        report = write_report(from_results(self.results_dir.parent, self.run_name),
                              self.results_dir)
        print(f"report: {len(report.files)} files in {report.out}")
        return report.files

    def _setup(self) -> JobEnv:
        from scenecl.benchmark.checkpoint import load_checkpoint
        from scenecl.benchmark.data.frames import FrameStore
        from scenecl.benchmark.data.prepare import ensure_dataset
        from scenecl.benchmark.device import configure_threads, resolve_device
        from scenecl.benchmark.pretrain import ensure_pretrained

        configure_threads()
        device = resolve_device(self.cfg.device)
        ensure_dataset(self.cfg)
        self.pretrained = ensure_pretrained(self.cfg)
        self.tracker = Tracker(self.tracking_uri, self.run_name, self.cfg.tracking.experiment,
                               local_artifacts(self.tracking_uri, self.cfg.runs_dir))
        self.tracker.log_config(self.cfg.to_dict())
        extra = load_checkpoint(self.pretrained).get("extra") or {}
        self.tracker.link_pretraining(extra.get("mlflow_run_id"))
        return JobEnv(device=device, frames=FrameStore(self.cfg))

    def inputs(self, job: Job) -> JobInputs:
        """The job's input checkpoints: the one it starts from, and the scene memories that
        earlier jobs of its chain kept (sequential replay)."""
        prev = dependency(self.cfg, self.specs, job)
        memory = []
        spec = self.specs.get(job.strategy)
        if spec is not None and spec.needs_memory and self.cfg.protocol == "sequential":
            k = self.cfg.data.scenes.index(job.scene)
            last = spec.rounds(self.cfg)
            memory = [self.memory_path(Job(job.strategy, s, last, job.seed))
                      for s in self.cfg.data.scenes[:k]]
        return JobInputs(pretrained=self.pretrained,
                         start=self.pretrained if prev is None else self.ckpt_path(prev),
                         scene_memory=memory)

    def _run_job(self, job: Job, env: JobEnv) -> None:
        spec = self.specs.get(job.strategy)
        selections = spec.selections if spec else ("last",)
        tags = {**job.tags, "protocol": self.cfg.protocol, "run": self.run_name,
                "kind": PRED, "selection": selections[0]}
        run_id = self.tracker.start_run(job.id, tags, params=self.cfg.to_dict())
        env.loggers = [make_avalanche_logger(self.tracker, run_id)]
        try:
            result = run_job(self.cfg, job, self.inputs(job),
                             JobOutputs(self.ckpt_path(job), self.memory_path(job)), env)
            self._log(job, run_id, result, tags)
        except BaseException:
            self.tracker.end_run(run_id, "FAILED")
            raise
        self._save_figure_data(job, result.figures)
        rows = [m.row(run=self.run_name, protocol=self.cfg.protocol, job=job.id, seed=job.seed,
                      scene=job.scene) for m in result.measurements]
        write_json_atomic(self.record_path(job), {
            "job": job.tags, "config_hash": self.cfg.hash(), "rows": rows,
            "pseudo_labels_from": result.labelled_by})  # fmt: skip
        self.tracker.end_run(run_id)

    def _log(self, job: Job, run_id: str, result: JobResult, tags: dict) -> None:
        """Measurements into the job's run; a network of another checkpoint selection into a
        child run of its own, so every adapted network has ``test/accuracy``."""
        by_run: dict[str, list[Measurement]] = {}
        for m in result.measurements:
            if m.kind == PRED and m.selection != tags["selection"]:
                by_run.setdefault(m.selection, []).append(m)
            else:
                by_run.setdefault("", []).append(m)
        cost = next((m.cost for m in result.measurements if m.kind == PRED), {})
        for selection, ms in by_run.items():
            rid = run_id if not selection else self.tracker.start_run(
                f"{job.id}/{selection}", {**tags, "selection": selection}, parent=run_id)
            for metrics, step in measurement_metrics(ms, job.scene):
                self.tracker.log_metrics(rid, metrics, step=step)
            numeric = {f"cost/{k}": v for k, v in cost.items() if isinstance(v, int | float)}
            self.tracker.log_metrics(rid, numeric)
            if selection:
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
        rows = []
        for job in self.jobs:
            rec = read_record(self.record_path(job))
            if rec is None:
                raise UserError(f"job {job.id} has no result in {self.run_dir}; rerun to finish")
            rows += rec["rows"]
        path = self.results_dir / "metrics.csv"
        with atomic_open(path, newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        log.info("wrote %d rows to %s", len(rows), path)
        if self.cfg.protocol == "sequential":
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

    from scenecl.benchmark.metrics.continual import backward_transfer, forgetting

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
    with atomic_open(path, newline="") as f:
        w = csv.DictWriter(f, fieldnames=SEQUENTIAL_COLUMNS)
        w.writeheader()
        w.writerows(out)


__all__ = ["Runner", "cli", "write_sequential"]
