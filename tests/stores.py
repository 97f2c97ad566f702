"""Tracking stores for the tests' runs: a copy of an empty one, where making one costs seconds."""

import shutil
from pathlib import Path

from scenecl.benchmark.files import file_lock

TEMPLATE = "empty-store"  # its folder, beside the session's shared caches


def empty_store(runs_dir: Path, template: Path) -> None:
    """``runs_dir/mlflow.db``: a copy of an MLflow store with its tables made and nothing in
    them, made once per session in ``template``. MLflow makes a new store's tables by running
    each of its schema migrations, ~5 s of CPU every time. Tests of a store made from nothing
    give the run a folder of their own (test_reliability's runs started together on a fresh
    folder, the servers' stores); a test marked ``no_store`` gets no runs folder at all."""
    from mlflow.tracking import MlflowClient

    made = template / "mlflow.db"
    template.mkdir(exist_ok=True)
    with file_lock(template):
        if not made.is_file():
            MlflowClient(f"sqlite:///{template / 'making.db'}").search_experiments()
            (template / "making.db").rename(made)
    runs_dir.mkdir(parents=True, exist_ok=True)
    if not (runs_dir / "mlflow.db").exists():
        shutil.copyfile(made, runs_dir / "mlflow.db")
