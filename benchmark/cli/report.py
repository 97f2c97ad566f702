"""``scenecl report``: tables, statistics and figures of a run (:mod:`scenecl.benchmark.report`),
from its metrics.csv or from MLflow; ``--check``: whether a results folder may be stale."""

from __future__ import annotations

import tempfile
from pathlib import Path

from scenecl.benchmark.errors import UserError
from scenecl.benchmark.home import project_path
from scenecl.benchmark.path_names import check_name
from scenecl.benchmark.report.sources import from_mlflow, from_results
from scenecl.benchmark.report.writer import (
    Report,
    _log_to_mlflow,
    write_report,
    write_versus,
)
from scenecl.benchmark.tracking import provenance


def cli(args) -> int:
    if args.check:
        return provenance.check(args.check)
    if args.run is not None:
        check_name(args.run, "--run")
    # where `scenecl run` writes with the default results_dir
    results_dir = Path(args.results_dir) if args.results_dir else project_path("results")
    if args.tracking_uri:
        with tempfile.TemporaryDirectory(prefix="scenecl-report-") as tmp:
            runs = from_mlflow(args.tracking_uri, args.experiment or "scenecl", args.run, Path(tmp))
            for run in runs:  # each run's name, as the store has it, becomes a folder
                check_name(run.name, f"run name at {args.tracking_uri}")
            for run in runs:
                if args.out:
                    out = Path(args.out) / run.name if len(runs) > 1 else Path(args.out)
                else:
                    out = results_dir / run.name
                report = write_report(run, out)
                _log_to_mlflow(run, report)
                _announce(report)
        return 0
    if args.experiment:
        raise UserError("--experiment needs --tracking-uri (the MLflow server to read it from)")
    if args.versus is not None and not args.run:
        raise UserError("--versus needs --run: the run to compare with it")
    if not args.run:
        raise UserError(
            "say which run: --run NAME (reads <results-dir>/NAME/metrics.csv) or "
            "--tracking-uri URI [--experiment NAME] (reads the runs logged to MLflow)"
        )
    run = from_results(results_dir, args.run)
    baseline = None
    if args.versus is not None:
        check_name(args.versus, "--versus")
        if args.versus == args.run:
            raise UserError(f"--versus {args.versus}: name a run other than --run")
        baseline = from_results(results_dir, args.versus)
    out = args.out or results_dir / args.run
    report = write_report(run, out)
    if baseline is not None:
        report.files += write_versus(run, baseline, out)
        report.markdown += "\n" + (Path(out) / "versus.md").read_text()
    _announce(report)
    return 0


def _announce(report: Report) -> None:
    print(report.markdown)
    print(f"report: {len(report.files)} files in {report.out}")
