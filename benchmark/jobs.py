"""Jobs of a benchmark run and the names of what they measure.

A job is one (strategy, scene, round, seed) adaptation, or the ``pretrained`` reference job of a
scene (1-Pred, 1-Pse, GT-Pse). Each finished job leaves a JSON record of its metric rows in the
run directory; that record is what makes a rerun skip it.
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path

PRETRAINED = "pretrained"
GROUND_TRUTH = "gt"

# metrics.csv columns, in order
COLUMNS = [
    "run", "protocol", "seed", "strategy", "scene", "round", "step", "method", "selection",
    "stream", "eval_scene", "accuracy", "miou", "mean_class_accuracy", "coverage", "pixels",
    "train_frames", "test_frames", "wall_s", "grad_steps", "samples_seen", "peak_rss_mb",
    "memory_bytes",
]  # fmt: skip


@dataclass(frozen=True)
class Job:
    strategy: str
    scene: str
    round: int
    seed: int

    @property
    def id(self) -> str:
        safe = self.strategy.replace(":", "-")
        return f"{safe}__{self.scene}__r{self.round}__s{self.seed}"

    @property
    def tags(self) -> dict[str, str]:
        return {k: str(v) for k, v in asdict(self).items()}


def short_name(strategy: str) -> str:
    return strategy.split(":", 1)[-1]


def method_label(strategy: str, round: int, kind: str) -> str:
    """The table column of a measurement (the paper's names).

    ``kind="pred"``: the network after ``round`` adaptation rounds (1-Pred is round 0).
    ``kind="pse"``: pseudo-labels made with that network (1-Pse from the pre-trained one)."""
    if kind == "pse":
        if strategy == GROUND_TRUTH:
            return "GT-Pse"
        if strategy in (PRETRAINED, "replay") or round == 0:
            return f"{round + 1}-Pse"
        return f"{round + 1}-Pse ({short_name(strategy)})"
    if strategy == PRETRAINED or round == 0:
        return "1-Pred"
    if strategy == "replay":
        return f"{round + 1}-Pred"
    if strategy == "finetune":
        return f"{round + 1}-FT"
    if strategy == "urma":
        return "URMA"
    return f"{round + 1}-{short_name(strategy)}"


def record_path(run_dir: Path, job: Job) -> Path:
    return Path(run_dir) / "jobs" / f"{job.id}.json"


def write_json_atomic(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1))
    os.replace(tmp, path)


def read_record(run_dir: Path, job: Job) -> dict | None:
    path = record_path(run_dir, job)
    if not path.is_file():
        return None
    return json.loads(path.read_text())
