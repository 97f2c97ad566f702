"""``scenecl run``: the grid of strategies × scenes × rounds × seeds.

Protocol ``independent`` (the paper): every scene adapts from the pre-trained weights; round r
labels the scene with the network after round r-1 and trains again (2-Pse → 3-Pred).

Each job's metric rows are written to ``runs/<run>/jobs/<job>.json`` when it finishes and the
weights it produced to ``runs/<run>/checkpoints/``, both atomically: a rerun skips finished jobs,
a killed job is redone from its start (deterministically, so with the same numbers), and
``--force`` redoes everything. ``results/<run>/metrics.csv`` is rebuilt from the records.
"""

from __future__ import annotations

import csv
import logging
import resource
import time
from pathlib import Path

import yaml

from benchmark.config import Config, load_config, save_config
from benchmark.errors import UserError
from benchmark.jobs import (
    COLUMNS,
    GROUND_TRUTH,
    PRETRAINED,
    Job,
    method_label,
    read_record,
    record_path,
    write_json_atomic,
)
from benchmark.tracking import Tracker, check_reachable, default_tracking_uri

log = logging.getLogger(__name__)


def cli(args) -> int:
    cfg = load_config(args.config, args.overrides)
    from strategies import check_names

    check_names(cfg.adapt.strategies)
    if isinstance(cfg.adapt.rounds, dict):
        check_names(cfg.adapt.rounds, key="adapt.rounds")
    run_name = args.run_name or cfg.name
    run_dir = Path(cfg.runs_dir) / run_name
    uri = args.tracking_uri or cfg.tracking.uri or default_tracking_uri(run_dir)
    check_reachable(uri)  # before any work starts
    Runner(cfg, run_name, uri, force=args.force).run()
    return 0


def rounds_of(cfg: Config, strategy: str) -> int:
    from strategies import SINGLE_ROUND

    return 1 if strategy in SINGLE_ROUND else cfg.adapt.rounds_of(strategy)


def plan(cfg: Config) -> list[Job]:
    """All jobs in execution order. Per seed: the reference job of every scene, then the
    adaptation jobs; a job runs after the one whose weights it starts from (:func:`previous`)."""
    jobs = []
    scenes, strategies = cfg.data.scenes, cfg.adapt.strategies
    for seed in cfg.seeds:
        jobs += [Job(PRETRAINED, scene, 0, seed) for scene in scenes]
        if cfg.protocol == "independent":
            pairs = [(scene, s) for scene in scenes for s in strategies]
        else:
            pairs = [(scene, s) for s in strategies for scene in scenes]
        for scene, s in pairs:
            jobs += [Job(s, scene, r, seed) for r in range(1, rounds_of(cfg, s) + 1)]
    return jobs


def previous(cfg: Config, job: Job) -> Job | None:
    """The job whose weights ``job`` starts from; None = the pre-trained network. Sequential:
    scene k starts from the network adapted through scene k-1."""
    if job.round > 1:
        return Job(job.strategy, job.scene, job.round - 1, job.seed)
    k = cfg.data.scenes.index(job.scene)
    if cfg.protocol == "sequential" and k > 0:
        before = cfg.data.scenes[k - 1]
        return Job(job.strategy, before, rounds_of(cfg, job.strategy), job.seed)
    return None


def job_seed(job: Job) -> int:
    import zlib

    return (job.seed * 1_000_003 + zlib.crc32(job.id.encode())) % 2**31


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class Runner:
    def __init__(self, cfg: Config, run_name: str, tracking_uri: str, force: bool = False):
        self.cfg = cfg
        self.run_name = run_name
        self.force = force
        self.run_dir = Path(cfg.runs_dir) / run_name
        self.results_dir = Path(cfg.results_dir) / run_name
        self.tracking_uri = tracking_uri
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

    def ckpt_path(self, job: Job) -> Path:
        return self.run_dir / "checkpoints" / f"{job.id}.pt"

    def done(self, job: Job) -> bool:
        return not self.force and read_record(self.run_dir, job) is not None

    # -- the run --------------------------------------------------------------------------
    def run(self) -> Path:
        from tqdm import tqdm

        jobs = plan(self.cfg)
        todo = [j for j in jobs if not self.done(j)]
        log.info("run %s: %d jobs, %d to do", self.run_name, len(jobs), len(todo))
        if not todo:
            print(f"run {self.run_name}: all {len(jobs)} jobs finished earlier (--force redoes)")
            path = self.write_metrics(jobs)
            self.write_report()
            return path
        self._setup()
        self.tracker.log_config(self.cfg.to_dict())
        try:
            for job in tqdm(todo, desc=f"run {self.run_name}", unit="job"):
                self._run_job(job)
        except BaseException:
            self.tracker.end("KILLED")
            raise
        path = self.write_metrics(jobs)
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
        from benchmark.report import write_report
        from benchmark.report.sources import from_results

        report = write_report(from_results(self.results_dir.parent, self.run_name),
                              self.results_dir)
        print(f"report: {len(report.files)} files in {report.out}")
        return report.files

    def _setup(self) -> None:
        import torch

        from benchmark.data.prepare import ensure_dataset
        from benchmark.device import configure_threads, resolve_device
        from benchmark.pretrain import ensure_pretrained
        from benchmark.scenario import AdaptationScenario

        configure_threads()
        self.device = resolve_device(self.cfg.device)
        ensure_dataset(self.cfg)
        self.pretrained_path = ensure_pretrained(self.cfg)
        local = not self.tracking_uri.startswith(("http://", "https://"))
        self.tracker = Tracker(
            self.tracking_uri, self.cfg.tracking.experiment or "scenecl", self.run_name,
            artifacts=self.run_dir / "mlartifacts" if local else None,
        )
        self.model: torch.nn.Module = self.load_model(self.pretrained_path)
        self.scenario = AdaptationScenario(self.cfg, lambda: self.model, self.device)
        self._memory = None

    def load_model(self, path: Path):
        from benchmark.checkpoint import model_from_checkpoint

        model, _ = model_from_checkpoint(
            path, self.device, self.cfg.model, tuple(self.cfg.data.image_size)
        )
        return model

    def _run_job(self, job: Job) -> None:
        from benchmark.device import seed_everything

        t0 = time.perf_counter()
        self._labelled_by = None  # weights hash of the network that labelled the experience
        seed_everything(job_seed(job))
        run_id = self.tracker.start_job(job.id, {**job.tags, "protocol": self.cfg.protocol,
                                                  "run": self.run_name}, self.cfg.to_dict())
        try:
            if job.strategy == PRETRAINED:
                rows = self._reference_job(job, run_id)
            else:
                rows = self._adaptation_job(job, run_id)
        except BaseException:
            self.tracker.end_job(run_id, "FAILED")
            raise
        wall = time.perf_counter() - t0
        for r in rows:
            r.setdefault("wall_s", round(wall, 2))
            r.setdefault("peak_rss_mb", round(peak_rss_mb(), 1))
        self.tracker.log_metrics(run_id, {"cost/wall_s": wall})
        record = {"job": job.tags, "rows": rows, "pseudo_labels_from": self._labelled_by}
        write_json_atomic(record_path(self.run_dir, job), record)
        self.tracker.end_job(run_id)

    def _row(self, job: Job, method: str, stream: str, eval_scene: str, m: dict, **extra):
        return {
            "run": self.run_name, "protocol": self.cfg.protocol, "seed": job.seed,
            "strategy": job.strategy, "scene": job.scene, "round": job.round,
            "step": extra.pop("step", 0), "method": method,
            "selection": extra.pop("selection", "last"), "stream": stream,
            "eval_scene": eval_scene, "accuracy": m["accuracy"], "miou": m["miou"],
            "mean_class_accuracy": m["mean_class_accuracy"],
            "coverage": m.get("coverage", 1.0), "pixels": m["pixels"], **extra,
        }  # fmt: skip

    @staticmethod
    def figure_frames(frames) -> list[int]:
        """The 4 adaptation frames shown in qualitative figures."""
        return [int(f * (len(frames.adapt) - 1)) for f in (0.1, 0.4, 0.6, 0.9)]

    def _save_figure_data(self, job: Job, name: str, **arrays) -> None:
        """Arrays for the report's figures (first seed only), merged into
        ``runs/<run>/figures_data/<name>_<scene>.npz``."""
        import os

        import numpy as np

        if job.seed != self.cfg.seeds[0]:
            return
        path = self.run_dir / "figures_data" / f"{name}_{job.scene}.npz"
        old = dict(np.load(path)) if path.is_file() else {}
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        np.savez_compressed(tmp, **(old | arrays))
        os.replace(tmp, path)

    def _pse_rows(self, job: Job, pl, method: str, run_id: str) -> list[dict]:
        # the multi-view consistency figure: voxel confidence when mapping 1-Pred vs 2-Pred
        tag = {"1-Pse": "1pred", "2-Pse": "2pred"}.get(method)
        if tag:
            view = pl.confidence[self.figure_frames(self.scenario.scene_frames(job.scene))[0]]
            self._save_figure_data(
                job, "consistency", **{f"conf_{tag}": pl.voxel_confidence, f"view_{tag}": view}
            )
        rows = [
            self._row(job, method, split, job.scene, pl.scores[split])
            for split in ("test", "adapt")
        ]
        self.tracker.log_metrics(
            run_id,
            {f"{method}/{s}/{k}": pl.scores[s][k] for s in ("test", "adapt")
             for k in ("accuracy", "miou")},
        )  # fmt: skip
        return rows

    def _evaluate(self, job: Job, model, method: str, run_id: str, **extra) -> list[dict]:
        """Accuracy/mIoU on the scene's test split (every scene's, in the sequential protocol:
        a row of the accuracy matrix) and on the pre-training test split."""
        from benchmark.metrics import ConfusionMatrix

        scenes = self.cfg.data.scenes
        if self.cfg.protocol == "sequential" and job.strategy != PRETRAINED:
            evaluated = scenes  # a row of the accuracy matrix
        else:
            evaluated = [job.scene]
        targets = [("test", s, self.scenario.scene_frames(s).test) for s in evaluated]
        targets.append(("pretrain_test", "pretrain", self.scenario.pretrain_test()))
        step = scenes.index(job.scene) if self.cfg.protocol == "sequential" else 0
        rows = []
        for stream, eval_scene, frames in targets:
            cm = ConfusionMatrix()
            cm.update(self.scenario.predict(frames.images, model), frames.labels)
            m = cm.compute()
            rows.append(self._row(job, method, stream, eval_scene, m, step=step, **extra))
            tag = f"{method}/{stream}" + (f"/{eval_scene}" if eval_scene != job.scene else "")
            self.tracker.log_metrics(
                run_id, {f"{tag}/accuracy": m["accuracy"], f"{tag}/miou": m["miou"]}, step=step
            )
        return rows

    def _reference_job(self, job: Job, run_id: str) -> list[dict]:
        """1-Pred (test + generalization), 1-Pse and GT-Pse of a scene."""
        self.model = self.load_model(self.pretrained_path)
        frames = self.scenario.scene_frames(job.scene)
        n = {"train_frames": len(frames.adapt), "test_frames": len(frames.test)}
        rows = self._evaluate(job, self.model, "1-Pred", run_id, **n)
        pl = self.scenario.pseudo_labels(frames)
        rows += self._pse_rows(job, pl, "1-Pse", run_id)
        gt = self.scenario.pseudo_labels(frames, ground_truth=True)
        rows += self._pse_rows(job, gt, "GT-Pse", run_id)
        self._log_pseudo_label_artifacts(run_id, job, frames, {"1-Pse": pl, "GT-Pse": gt})
        idx = self.figure_frames(frames)
        self._save_figure_data(
            job, "qualitative", images=frames.adapt.images[idx],
            **{"1-Pred": self.scenario.predict(frames.adapt.images[idx]), "1-Pse": pl.adapt[idx],
               "GT": frames.adapt.labels[idx]},
        )  # fmt: skip
        for r in rows:
            r.update(n)
        return rows

    def _adaptation_job(self, job: Job, run_id: str) -> list[dict]:
        from benchmark.checkpoint import save_checkpoint
        from strategies import SINGLE_ROUND, build_strategy
        from strategies.base import CostMeter, StrategyContext

        prev = previous(self.cfg, job)
        start = self.pretrained_path if prev is None else self.ckpt_path(prev)
        self.model = self.load_model(start)
        k = self.cfg.data.scenes.index(job.scene)
        exp = self.scenario.train_stream[k]  # pseudo-labelled now, by the current network
        self._labelled_by = exp.pseudo_labels.source
        rows = []
        if prev is not None and prev.scene == job.scene:  # r-Pse of a later round
            method = method_label(job.strategy, job.round - 1, "pse")
            rows += self._pse_rows(job, exp.pseudo_labels, method, run_id)
        memory, memory_bytes = None, 0
        if job.strategy == "replay":
            memory, memory_bytes = self.replay_memory(job)
        meter = CostMeter()
        ctx = StrategyContext(
            cfg=self.cfg, device=self.device, seed=job_seed(job),
            evaluator=self._evaluator(run_id), plugins=[meter], memory=memory,
            pretrain_data=self.pretrain_memory()[0],
            eval_streams=[self.scenario.test_stream[k]],
        )  # fmt: skip
        strategy = build_strategy(job.strategy, self.model, ctx)
        strategy.train(exp, drop_last=True)
        cost = {
            "grad_steps": meter.steps, "samples_seen": meter.samples,
            "peak_rss_mb": round(meter.peak_rss / 2**20, 1), "memory_bytes": memory_bytes,
            "train_frames": len(exp.dataset),
            "test_frames": len(self.scenario.test_stream[k].dataset),
        }  # fmt: skip
        method = method_label(job.strategy, job.round, "pred")
        if job.strategy in SINGLE_ROUND and hasattr(strategy, "load_best"):
            rows += self._urma_rows(job, strategy, run_id, cost)
        else:
            rows += self._evaluate(job, self.model, method, run_id, **cost)
        if method == "2-Pred":
            frames = self.scenario.scene_frames(job.scene)
            images = frames.adapt.images[self.figure_frames(frames)]
            self._save_figure_data(job, "qualitative", **{method: self.scenario.predict(images)})
        save_checkpoint(
            self.ckpt_path(job), self.model, self.cfg.model, tuple(self.cfg.data.image_size),
            config=self.cfg.to_dict(), metrics={r["stream"]: r["accuracy"] for r in rows},
            epoch=job.round,
        )  # fmt: skip
        if self.cfg.protocol == "sequential" and job.strategy == "replay":
            self._keep_scene_memory(job, exp)
        if job.round == rounds_of(self.cfg, job.strategy) and job.strategy not in SINGLE_ROUND:
            frames = self.scenario.scene_frames(job.scene)
            pl = self.scenario.pseudo_labels(frames)  # (R+1)-Pse from the final network
            rows += self._pse_rows(job, pl, method_label(job.strategy, job.round, "pse"), run_id)
        self.tracker.log_metrics(run_id, {f"cost/{k}": v for k, v in cost.items()})
        return rows

    # -- replay memory --------------------------------------------------------------------
    def pretrain_memory(self):
        """N_M pre-training frames with ground truth, drawn once per run: the replay memory,
        and the data that primes regularisers (LwF, EWC) with the pre-training task."""
        if self._memory is None:
            from benchmark.scenario import segmentation_dataset
            from strategies.replay import draw_memory

            pool = self.scenario.pretrain_train()
            idx = draw_memory(len(pool), self.cfg.adapt.replay, seed=0)
            images, labels = pool.images[idx], pool.labels[idx]
            self._memory = (segmentation_dataset(images, labels), images.nbytes + labels.nbytes)
        return self._memory

    def _scene_memory_path(self, job: Job) -> Path:
        return self.run_dir / "memory" / f"{job.id}.npz"

    def replay_memory(self, job: Job):
        """The pre-training memory plus, in the sequential protocol, up to
        ``replay.scene_memory_size`` pseudo-labelled samples of the scenes adapted before."""
        import numpy as np
        from avalanche.benchmarks.utils import concat_datasets

        from benchmark.scenario import segmentation_dataset

        memory, nbytes = self.pretrain_memory()
        slots = self.cfg.adapt.replay.scene_memory_size
        if self.cfg.protocol != "sequential" or not slots:
            return memory, nbytes
        k = self.cfg.data.scenes.index(job.scene)
        last = rounds_of(self.cfg, job.strategy)
        past = [Job(job.strategy, s, last, job.seed) for s in self.cfg.data.scenes[:k]]
        parts = [memory]
        for p in past:
            with np.load(self._scene_memory_path(p)) as z:
                n = slots // len(past)
                images, labels = z["images"][:n], z["labels"][:n]
            parts.append(segmentation_dataset(images, labels))
            nbytes += images.nbytes + labels.nbytes
        return (concat_datasets(parts) if len(parts) > 1 else memory), nbytes

    def _keep_scene_memory(self, job: Job, exp) -> None:
        """Save a seeded random subset of this scene's pseudo-labelled samples for later scenes."""
        import os

        import numpy as np

        slots = self.cfg.adapt.replay.scene_memory_size
        if not slots or job.round != rounds_of(self.cfg, job.strategy):
            return
        images, labels = self.scenario.scene_frames(job.scene).adapt.images, exp.pseudo_labels.adapt
        rng = np.random.default_rng(job_seed(job))
        idx = rng.permutation(len(images))[:slots]  # random order: any prefix is a random subset
        path = self._scene_memory_path(job)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.npz")
        np.savez(tmp, images=images[idx], labels=labels[idx])
        os.replace(tmp, path)

    def _urma_rows(self, job: Job, strategy, run_id: str, cost: dict) -> list[dict]:
        """URMA's last epoch, and its best epoch by test accuracy: the paper's oracle choice."""
        rows = self._evaluate(job, self.model, "URMA (last)", run_id, **cost)
        strategy.load_best()
        rows += self._evaluate(
            job, self.model, "URMA", run_id, selection="oracle-best-epoch", **cost
        )
        return rows

    def _evaluator(self, run_id: str):
        from avalanche.evaluation.metrics import loss_metrics
        from avalanche.training.plugins import EvaluationPlugin

        from benchmark.plugin_metrics import segmentation_metrics
        from benchmark.tracking import make_avalanche_logger

        return EvaluationPlugin(
            loss_metrics(epoch=True),
            *segmentation_metrics(experience=True, stream=True),
            loggers=[make_avalanche_logger(self.tracker, run_id)],
        )

    def _log_pseudo_label_artifacts(self, run_id, job, frames, pls: dict) -> None:
        import json
        import tempfile

        from benchmark.figures import label_grid

        with tempfile.TemporaryDirectory() as tmp:
            summary = Path(tmp) / f"pseudo_labels_{job.scene}.json"
            summary.write_text(
                json.dumps({k: {"scores": v.scores, "summary": v.summary} for k, v in pls.items()},
                           indent=1)
            )  # fmt: skip
            self.tracker.log_artifact(run_id, summary)
            idx = self.figure_frames(frames)
            png = Path(tmp) / f"qualitative_{job.scene}.png"
            label_grid(
                frames.adapt.images[idx],
                {"1-Pred": self.scenario.predict(frames.adapt.images[idx])}
                | {k: v.adapt[idx] for k, v in pls.items()}
                | {"GT": frames.adapt.labels[idx]},
                png,
            )
            self.tracker.log_artifact(run_id, png)

    # -- results --------------------------------------------------------------------------
    def write_metrics(self, jobs: list[Job]) -> Path:
        rows = []
        for job in jobs:
            rec = read_record(self.run_dir, job)
            if rec is None:
                raise UserError(f"job {job.id} has no result in {self.run_dir}; rerun to finish")
            rows += rec["rows"]
        path = self.results_dir / "metrics.csv"
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(".metrics.csv.tmp")
        with tmp.open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=COLUMNS, extrasaction="ignore")
            w.writeheader()
            w.writerows(rows)
        tmp.replace(path)
        log.info("wrote %d rows to %s", len(rows), path)
        if self.cfg.protocol == "sequential":
            write_sequential(self.cfg, rows, self.results_dir / "sequential.csv")
        print(f"results: {path}")
        return path


SEQUENTIAL_COLUMNS = [
    "strategy", "seed", "kind", "step", "trained_scene", "eval_scene", "accuracy", "miou",
]  # fmt: skip


def write_sequential(cfg: Config, rows: list[dict], path: Path) -> None:
    """The accuracy matrix (after each step, every scene's test score) and, per strategy and
    seed, backward transfer and forgetting of accuracy and mIoU.

    ``kind`` is ``matrix`` (one cell per row), ``bwt`` or ``forgetting``."""
    import numpy as np

    from benchmark.continual_metrics import backward_transfer, forgetting

    scenes = cfg.data.scenes
    out = []
    for seed in cfg.seeds:
        for s in cfg.adapt.strategies:
            last = rounds_of(cfg, s)
            R = {m: np.full((len(scenes), len(scenes)), np.nan) for m in ("accuracy", "miou")}
            for r in rows:
                key = (r["strategy"], r["seed"], r["round"], r["stream"], r["method"])
                if key != (s, seed, last, "test", method_label(s, last, "pred")):
                    continue
                t, i = scenes.index(r["scene"]), scenes.index(r["eval_scene"])
                for m in R:
                    R[m][t, i] = r[m]
                out.append({"strategy": s, "seed": seed, "kind": "matrix", "step": t,
                            "trained_scene": r["scene"], "eval_scene": r["eval_scene"],
                            "accuracy": r["accuracy"], "miou": r["miou"]})  # fmt: skip
            for kind, fn in (("bwt", backward_transfer), ("forgetting", forgetting)):
                out.append({"strategy": s, "seed": seed, "kind": kind,
                            **{m: fn(R[m]) for m in R}})  # fmt: skip
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=SEQUENTIAL_COLUMNS)
        w.writeheader()
        w.writerows(out)


__all__ = ["Runner", "plan", "cli", "GROUND_TRUTH"]
