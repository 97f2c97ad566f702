"""Where a report's inputs come from: a run's results folder, or its MLflow parent run.

Results folder ``<results-dir>/<run>/``: ``metrics.csv`` (required), ``timings.csv`` (each job's
wall time and peak memory, joined to its rows; older runs kept them in metrics.csv),
``sequential.csv`` and ``config.yaml`` (optional); arrays for figures in
``<runs_dir>/<run>/figures_data/`` (runs_dir from config.yaml, default ``runs``) or
``<results-dir>/<run>/figures_data/``.

MLflow: parent runs (tag ``scenecl.kind = parent``) of an experiment, named by the tag
``scenecl.run_name``, with ``metrics.csv`` (required), ``timings.csv``, ``sequential.csv``,
``config.yaml`` and a ``figures_data/`` folder as artifacts; without a config.yaml artifact the
config is rebuilt from the run's params (the runner logs the flattened config).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import pandas as pd
import yaml

from scenecl.benchmark.errors import UserError
from scenecl.benchmark.home import project_path
from scenecl.benchmark.pipeline.measurement import ONLINE_TIMINGS, TIMINGS, TIMINGS_FILE
from scenecl.benchmark.tracking.tracker import check_reachable, client

if TYPE_CHECKING:
    from mlflow.entities import Run

RUN_NAME_TAG = "scenecl.run_name"  # = benchmark.tracking.RUN_NAME_TAG (not imported: no mlflow)
PARENT_FILTER = "tags.`scenecl.kind` = 'parent'"


@dataclass
class RunData:
    name: str
    metrics: pd.DataFrame
    source: str
    config: dict = field(default_factory=dict)
    sequential: pd.DataFrame | None = None
    figures_data: Path | None = None
    mlflow: tuple[str, str] | None = None  # (tracking uri, parent run id)

    @property
    def scenes(self) -> list[str] | None:
        scenes = self.config.get("data", {}).get("scenes")
        return [str(s) for s in scenes] if isinstance(scenes, list) else None

    @property
    def data_source(self) -> str | None:
        return self.config.get("data", {}).get("source")


def read_csv(path: Path, what: str) -> pd.DataFrame:
    try:
        return pd.read_csv(path, dtype={"scene": str, "eval_scene": str, "trained_scene": str})
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as e:
        raise UserError(
            f"cannot read {what} {path}: {e}. Regenerate it with `scenecl run`"
        ) from None


def read_metrics(metrics: Path, timings: Path | None) -> pd.DataFrame:
    """metrics.csv with each job's timings (``timings``, when there is one) on its rows."""
    df = read_csv(metrics, "metrics")
    if timings is None or not timings.is_file() or "job" not in df.columns:
        return df
    t = read_csv(timings, "timings")
    missing = [c for c in ("job", *TIMINGS) if c not in t.columns]
    if missing:
        raise UserError(f"{timings} has no column {missing[0]!r}: it is not one that "
                        "`scenecl run` wrote. Regenerate it with `scenecl run`")
    kept = [*TIMINGS, *(c for c in ONLINE_TIMINGS if c in t.columns)]
    return df.drop(columns=[c for c in kept if c in df.columns]).merge(
        t[["job", *kept]].drop_duplicates("job"), on="job", how="left")


def _read_yaml(path: Path) -> dict:
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise UserError(f"cannot read {path}: {e}") from None
    if not isinstance(data, dict):
        raise UserError(f"{path} must hold a mapping (a scenecl config)")
    return data


def from_results(results_dir: str | Path, name: str) -> RunData:
    folder = Path(results_dir) / name
    metrics = folder / "metrics.csv"
    if not metrics.is_file():
        runs = sorted(p.parent.name for p in Path(results_dir).glob("*/metrics.csv"))
        have = f"runs there: {', '.join(runs)}" if runs else "no run there has a metrics.csv"
        raise UserError(
            f"no {metrics}: run `scenecl run --config ... --run-name {name}` first, or pick "
            f"another --run / --results-dir ({have})"
        )
    config = _read_yaml(folder / "config.yaml") if (folder / "config.yaml").is_file() else {}
    seq = folder / "sequential.csv"
    runs_dir = project_path(config.get("runs_dir", "runs"))
    figures = [runs_dir / name / "figures_data", folder / "figures_data"]
    return RunData(
        name=name, metrics=read_metrics(metrics, folder / TIMINGS_FILE), source=str(metrics),
        config=config,
        sequential=read_csv(seq, "sequential table") if seq.is_file() else None,
        figures_data=next((f for f in figures if f.is_dir()), None),
    )  # fmt: skip


def _unflatten(params: dict[str, str]) -> dict:
    """The runner's flattened config params (``data.source`` → value) as a nested dict."""
    out: dict = {}
    for key, raw in params.items():
        node = out
        *parents, leaf = key.split(".")
        for p in parents:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                break
        else:
            try:
                node[leaf] = yaml.safe_load(raw)
            except yaml.YAMLError:
                node[leaf] = raw
    return out


def from_mlflow(uri: str, experiment: str, name: str | None, download_dir: Path) -> list[RunData]:
    """The latest parent run of each run name (or of ``name``) that has a metrics.csv."""

    check_reachable(uri)
    c = client(uri)
    exp = c.get_experiment_by_name(experiment)
    if exp is None:
        names = ", ".join(e.name for e in c.search_experiments()) or "none"
        raise UserError(
            f"no MLflow experiment {experiment!r} at {uri} (experiments there: {names}); "
            "pass --experiment with one of them"
        )
    filt = PARENT_FILTER + (f" and tags.`{RUN_NAME_TAG}` = '{name}'" if name else "")
    found = c.search_runs([exp.experiment_id], filt, order_by=["attributes.start_time DESC"])
    latest: dict[str, Run] = {}
    for run in found:
        latest.setdefault(run.data.tags.get(RUN_NAME_TAG, run.info.run_name), run)
    out = []
    for run_name, run in latest.items():
        run_id = run.info.run_id
        have = {a.path for a in c.list_artifacts(run_id)}
        if "metrics.csv" not in have:
            continue
        dst = download_dir / run_id
        dst.mkdir(parents=True, exist_ok=True)
        fetched = {p: Path(c.download_artifacts(run_id, p, str(dst))) for p in have & {
            "metrics.csv", TIMINGS_FILE, "sequential.csv", "config.yaml", "figures_data"}}
        config = (
            _read_yaml(fetched["config.yaml"]) if "config.yaml" in fetched
            else _unflatten(run.data.params)
        )  # fmt: skip
        out.append(RunData(
            name=run_name, metrics=read_metrics(fetched["metrics.csv"], fetched.get(TIMINGS_FILE)),
            source=f"{uri} run {run_id} metrics.csv", config=config,
            sequential=(read_csv(fetched["sequential.csv"], "sequential table")
                        if "sequential.csv" in fetched else None),
            figures_data=fetched.get("figures_data"), mlflow=(uri, run_id),
        ))  # fmt: skip
    if not out:
        which = f"named {name!r} " if name else ""
        raise UserError(
            f"no parent run {which}with a metrics.csv artifact in experiment {experiment!r} at "
            f"{uri} ({len(found)} parent run(s) found); a finished `scenecl run` logs it"
        )
    return out
