"""What each strategy spent: wall time, gradient steps, samples seen, peak memory and the
replay buffer, per strategy and round (mean over the jobs, i.e. scenes × seeds, and total)."""

from __future__ import annotations

import numpy as np
import pandas as pd

from scenecl.benchmark.pipeline.measurement import LABELLED, PSE
from scenecl.benchmark.report.names import Namer, display_name
from scenecl.benchmark.report.tables import (
    check_metrics,
    markdown_table,
    method_meta,
    method_order,
)
from scenecl.benchmark.runtime.progress import duration

COST_COLUMNS = ("wall_s", "grad_steps", "samples_seen", "peak_rss_mb", "memory_bytes")


def _made(df: pd.DataFrame) -> pd.Series:
    """Rows that score a network a job made (not a labelling: its pseudo-labels, or the
    labelling network on the frames it labelled)."""
    return (df["kind"] != PSE) & (df["stream"] != LABELLED)


def job_costs(df: pd.DataFrame, columns=COST_COLUMNS) -> pd.DataFrame:
    """One line per job: its strategy and round (those of the network it made), and its cost
    ``columns`` (every row of a job carries the same)."""
    if "job" not in df.columns:
        return pd.DataFrame()
    d = df.copy()
    for c in columns:
        d[c] = pd.to_numeric(d[c], errors="coerce") if c in d.columns else np.nan
    costs = d.groupby("job", dropna=False)[list(columns)].max()
    keys = ["strategy", "round", "scene", "seed"]
    made = d[_made(d)].drop_duplicates("job").set_index("job")[keys]
    return made.join(costs, how="inner").reset_index().sort_values(keys, kind="stable")


def cost_table(df: pd.DataFrame, name: Namer = display_name) -> pd.DataFrame:
    """Per strategy and round: number of jobs, mean and total of time/steps/samples, peak RSS
    (max) and buffer bytes (mean); ``name`` makes the methods' names (:mod:`.names`)."""
    df = check_metrics(df, name=name)
    jobs = job_costs(df)
    if jobs.empty:
        return jobs
    g = jobs.groupby(["strategy", "round"], sort=True)
    nets = df[_made(df) & df["job"].isin(jobs["job"])]
    meta = method_meta(df)
    made = nets.groupby(["strategy", "round"])["method"].agg(
        lambda m: ", ".join(method_order(m, meta)))
    out = pd.DataFrame({
        "methods": made.reindex(g.size().index).fillna(""),
        "jobs": g.size(),
        "wall_s_mean": g["wall_s"].mean(), "wall_s_total": g["wall_s"].sum(min_count=1),
        "grad_steps_mean": g["grad_steps"].mean(),
        "grad_steps_total": g["grad_steps"].sum(min_count=1),
        "samples_seen_mean": g["samples_seen"].mean(),
        "samples_seen_total": g["samples_seen"].sum(min_count=1),
        "peak_rss_mb_max": g["peak_rss_mb"].max(), "memory_bytes_mean": g["memory_bytes"].mean(),
    })  # fmt: skip
    return out.reset_index()


COUNT_SUMS = ("jobs", "grad_steps_total", "samples_seen_total")


def to_csv(table: pd.DataFrame, path) -> None:
    """cost.csv: sums of counts as integers, everything else to two decimals (the sums of
    float seconds are float noise beyond)."""
    out = table.copy()
    for c in out.columns:
        if c in COUNT_SUMS:
            out[c] = out[c].round().astype("Int64")
        elif pd.api.types.is_float_dtype(out[c]):
            out[c] = out[c].round(2)
    out.to_csv(path, index=False)


def _num(v, fmt: str) -> str:
    return "–" if v is None or not np.isfinite(v) else format(v, fmt)


def _time(seconds) -> str:
    return "–" if seconds is None or not np.isfinite(seconds) else duration(seconds)


def to_markdown(table: pd.DataFrame) -> str:
    if table.empty:
        return "No cost columns in metrics.csv.\n"
    header = [
        "Strategy", "Round", "Methods", "Jobs", "Wall/job (s)", "Wall total",
        "Steps/job", "Steps total", "Samples/job", "Samples total", "Peak RSS (MB)",
        "Buffer (MiB)",
    ]  # fmt: skip
    rows = [
        [
            str(r.strategy), str(r.round), r.methods, str(r.jobs), _num(r.wall_s_mean, ".1f"),
            _time(r.wall_s_total), _num(r.grad_steps_mean, ",.1f"),
            _num(r.grad_steps_total, ",.0f"), _num(r.samples_seen_mean, ",.1f"),
            _num(r.samples_seen_total, ",.0f"), _num(r.peak_rss_mb_max, ",.0f"),
            _num(r.memory_bytes_mean / 2**20, ",.1f"),
        ]  # fmt: skip
        for r in table.itertuples()
    ]
    total = table[["wall_s_total", "grad_steps_total", "samples_seen_total"]].sum(min_count=1)
    rows.append([
        "**all**", "", "", str(int(table["jobs"].sum())), "", _time(total.wall_s_total),
        "", _num(total.grad_steps_total, ",.0f"), "", _num(total.samples_seen_total, ",.0f"),
        _num(table["peak_rss_mb_max"].max(), ",.0f"), "",
    ])  # fmt: skip
    intro = (
        "Per strategy and round; per-job values are means over scenes × seeds. Round 0 of "
        "`pretrained` is the reference job (evaluation and 1-Pse/GT-Pse mapping, no training). "
        "Means to one decimal (a mean of whole steps may be a half). Peak RSS: the largest "
        "over the jobs. Buffer: the replay memory's bytes.\n\n"
    )
    return intro + markdown_table(header, rows, "lrlrrrrrrrrr")
