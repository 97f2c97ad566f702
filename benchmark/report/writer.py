"""``scenecl report``: the paper's table (Markdown, LaTeX, CSV), paired statistics, the cost
table, the sequential protocol's transfer summary, and figures, from a run's ``metrics.csv``.

Outputs, in ``<results-dir>/<run>/`` unless ``--out`` says otherwise:

- ``table.md`` / ``table.tex`` / ``table.csv``: Table tab:verify (``tables``), plus in table.md
  the pseudo-labels' quality on the adaptation frames;
- ``stats.md`` / ``stats.csv``: paired comparisons with the scene as the unit (``stats``);
- ``findings.md`` / ``findings.csv``: the paper's findings tested on the run, with verdicts
  (``findings``);
- ``cost.md`` / ``cost.csv``: time, steps, samples, memory per strategy and round (``cost``);
- ``diagnostics.md`` / ``diagnostics.csv``: per scene and label source, the labelling network
  next to its pseudo-labels and the map's consistency (``diagnostics``; not for a metrics.csv
  without the diagnostic columns);
- ``sequential.md`` and ``sequential_accuracy.png`` when the run is sequential (``sequential``);
- ``paper.md`` for ScanNet runs (``data.source: scannet``): ours next to the published numbers;
- ``provenance.md``: the code, versions and machine of the run, from the ``provenance.json``
  that ``scenecl run`` writes beside ``metrics.csv`` (``scenecl report --check`` compares it with
  the code's history);
- ``bars_accuracy.png`` / ``bars_miou.png`` and the figures of ``figures_data/*.npz``
  (``plots``);
- with ``--versus BASE``, ``versus.md`` / ``versus.csv``: the findings against another run of
  the same scenes, paired by scene (``versus``).

An online run (``protocol: online``) has its own table, findings and curves instead of the
paper's (``online``): ``table.md`` / ``table.tex`` / ``table.csv`` one row per strategy
(prequential, test and generalization scores, compute per frame), ``online_accuracy.png``
(accuracy over the frames seen), ``findings.md`` / ``findings.csv`` and ``stats.md`` /
``stats.csv`` of its claims; no pseudo-label table, ``paper.md`` or bars.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path

from scenecl.benchmark.errors import UserError
from scenecl.benchmark.files import reported_full
from scenecl.benchmark.report import (
    cost,
    diagnostics,
    findings,
    online,
    paper,
    plots,
    sequential,
    stats,
    tables,
    versus,
)
from scenecl.benchmark.report.names import display_name, online_name
from scenecl.benchmark.report.sources import RunData
from scenecl.benchmark.tracking import provenance
from scenecl.benchmark.tracking.tracker import client

log = logging.getLogger(__name__)


@dataclass
class Report:
    out: Path
    table: tables.ResultTable
    markdown: str
    files: list[Path] = field(default_factory=list)


def write_report(run: RunData, out: str | Path) -> Report:
    """The run's tables, statistics and figures into ``out``."""
    with reported_full(out):  # a full disk: one line naming the report's folder
        return _write_report(run, Path(out))


@dataclass
class _Folder:
    """The report's folder and the files written into it, in order."""

    path: Path
    files: list[Path] = field(default_factory=list)

    def write(self, name: str, text: str) -> None:
        (self.path / name).write_text(text)
        self.files.append(self.path / name)

    def csv(self, name: str, frame) -> None:
        frame.to_csv(self.path / name, index=False)
        self.files.append(self.path / name)


def _write_report(run: RunData, out: Path) -> Report:
    out.mkdir(parents=True, exist_ok=True)
    folder = _Folder(out)
    write, files = folder.write, folder.files

    is_online = online.is_online(run)
    if is_online:
        table, markdown = _online_tables(run, folder)
    else:
        table, markdown = _paper_tables(run, folder)

    costs = cost.cost_table(run.metrics, online_name if is_online else display_name)
    write("cost.md", f"## Cost, run {run.name}\n\n" + cost.to_markdown(costs))
    if not costs.empty:
        cost.to_csv(costs, out / "cost.csv")
        files.append(out / "cost.csv")

    diag = diagnostics.diagnostics_table(run.metrics, scenes=run.scenes)
    if diag is not None:
        write("diagnostics.md", f"## Pseudo-label diagnostics, run {run.name}\n\n"
              + diagnostics.to_markdown(diag))  # fmt: skip
        diag.round(4).to_csv(out / "diagnostics.csv", index=False)
        files.append(out / "diagnostics.csv")

    seq = (
        sequential.matrix_rows(run.sequential) if run.sequential is not None
        else sequential.rows_from_metrics(run.metrics)
    )  # fmt: skip
    if seq is not None and not seq.empty:
        write("sequential.md", f"## Sequential protocol, run {run.name}\n\n"
              + sequential.to_markdown(seq))  # fmt: skip
        matrices = {s: sequential.matrix(seq, s) for s in dict.fromkeys(seq["strategy"])}
        files.append(plots.sequential_heatmap(
            matrices, out / "sequential_accuracy.png", "accuracy (%)",
            title=f"{run.name}: accuracy after each sequential step"))  # fmt: skip

    if run.data_source == "scannet" and not is_online:
        write("paper.md", f"## Run {run.name} next to Frey et al. 2022 (Table tab:verify)\n\n"
              + paper.comparison_markdown(table) + "\n## The published table\n\n"
              + tables.to_markdown(paper.paper_table()))  # fmt: skip

    if (prov := _provenance(run)) is not None:
        write("provenance.md", provenance.to_markdown(prov, f"Provenance, run {run.name}"))

    if not is_online:
        for metric in tables.METRICS:
            files.append(plots.bar_chart(table, metric, out / f"bars_{metric}.png"))
    if run.figures_data is not None:
        files += plots.figures_from_data(run.figures_data, out)
    return Report(out=out, table=table, markdown=markdown, files=files)


def _paper_tables(run: RunData, folder: _Folder) -> tuple[tables.ResultTable, str]:
    """The paper's table, its paired statistics and findings."""
    run.metrics = tables.check_metrics(run.metrics, run.source)  # display names, kinds
    table = tables.build_table(run.metrics, scenes=run.scenes, title=run.name, source=run.source)
    markdown = f"## Run {run.name}\n\n" + tables.to_markdown(table)
    if (run.metrics["stream"] == tables.PSEUDO_LABELS.stream).any():
        pl = tables.build_table(
            run.metrics, blocks=(tables.PSEUDO_LABELS,), scenes=run.scenes, title=run.name,
            source=run.source,
        )  # fmt: skip
        markdown += f"\n## {tables.PSEUDO_LABELS.name}\n\n" + tables.to_markdown(pl)
    folder.write("table.md", markdown)
    folder.write("table.tex", tables.to_latex(table))
    tables.to_csv(table, folder.path / "table.csv")
    folder.files.append(folder.path / "table.csv")

    tested = findings.findings(table)
    _claims(run, folder, stats.compare_all(table), tested,
            f"## Findings of the paper, run {run.name}\n\n"
            + findings.to_markdown(tested, table))  # fmt: skip
    return table, markdown


def _online_tables(run: RunData, folder: _Folder) -> tuple[tables.ResultTable, str]:
    """An online run's table, its curves, and the paired statistics and findings of its
    claims (:mod:`.online`)."""
    run.metrics = tables.check_metrics(run.metrics, run.source, online_name)
    table = online.build(run.metrics, scenes=run.scenes, title=run.name, source=run.source)
    markdown = f"## Run {run.name}, online protocol\n\n" + online.to_markdown(table)
    folder.write("table.md", markdown)
    folder.write("table.tex", online.to_latex(table))
    online.to_csv(table, folder.path / "table.csv")
    folder.files.append(folder.path / "table.csv")

    curves = online.stream_curves(run.metrics, table.rows)
    if curves is not None and curves.lines:
        folder.files.append(plots.curves(
            curves.lines, folder.path / "online_accuracy.png", "frames seen",
            "accuracy of the chunk (%)", title=f"{run.name}: accuracy while adapting online",
            caption=curves.caption()))

    tested = online.findings(table)
    _claims(run, folder, stats.compare_all(table.scores, online.comparisons(table)), tested,
            f"## Online findings, run {run.name}\n\n"
            + online.findings_markdown(tested, table))  # fmt: skip
    return table.scores, markdown


def _claims(run: RunData, folder: _Folder, comparisons: list[stats.Comparison],
            tested: list[findings.Finding], findings_md: str) -> None:
    """``stats.md``/``.csv`` (the paired comparisons) and ``findings.md``/``.csv``."""
    folder.write("stats.md", f"## Paired comparisons, run {run.name}\n\n"
                 + stats.to_markdown(comparisons))  # fmt: skip
    folder.csv("stats.csv", stats.to_frame(comparisons))
    folder.write("findings.md", findings_md)
    folder.csv("findings.csv", findings.to_frame(tested))


def write_versus(run: RunData, baseline: RunData, out: str | Path) -> list[Path]:
    """``versus.md`` / ``versus.csv`` in ``out``: the paper's findings in ``run`` against
    ``baseline``, paired by scene (:mod:`.versus`)."""
    for r in (run, baseline):
        if online.is_online(r):
            raise UserError(f"--versus: run {r.name} is an online run; the comparison is of "
                            "the paper's findings, which online runs do not measure")
    run_table, base_table = (
        tables.build_table(tables.check_metrics(r.metrics, r.source), scenes=r.scenes,
                           title=r.name, source=r.source) for r in (run, baseline))
    rows = versus.versus(run_table, base_table)
    with reported_full(out):
        folder = _Folder(Path(out))
        folder.path.mkdir(parents=True, exist_ok=True)
        folder.write("versus.md", f"## Run {run.name} against run {baseline.name}\n\n"
                     + versus.to_markdown(rows, run.name, baseline.name))  # fmt: skip
        folder.csv("versus.csv", versus.to_frame(rows))
    return folder.files


def _provenance(run: RunData) -> dict | None:
    """The provenance.json beside a results folder's metrics.csv (MLflow sources have none)."""
    path = Path(run.source).with_name(provenance.FILE)
    if run.mlflow is not None or Path(run.source).name != "metrics.csv" or not path.is_file():
        return None
    try:
        return provenance.read_provenance(path)
    except UserError as e:  # the tables do not depend on it
        log.warning("no provenance.md: %s", e)
        return None


def _log_to_mlflow(run: RunData, report: Report) -> None:

    assert run.mlflow is not None  # a run read from MLflow
    uri, run_id = run.mlflow
    c = client(uri)
    for f in report.files:
        c.log_artifact(run_id, str(f), "report")


__all__ = ["write_report", "write_versus", "Report", "RunData"]
