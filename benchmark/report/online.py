"""The report of an online run (``protocol: online``, :mod:`scenecl.benchmark.pipeline.online`):
one row per strategy instead of the paper's table, whose columns are rounds of map labelling.

- the table (``table.md`` / ``table.tex`` / ``table.csv``): per strategy, the prequential
  accuracy and mIoU (stream ``prequential``: every frame scored on the prediction made before the
  network adapted on it, the whole stream's pixels pooled), the final network on the scene's
  test frames (stream ``test``) and on generalization (``pretrain_test``), and the compute per
  frame of the stream: milliseconds to predict, to fuse in the map and to adapt (timings.csv),
  gradient steps, peak memory. The reference jobs' rows follow (1-Pred is Frozen's network);
- the curves (``online_accuracy.png``): the accuracy of each chunk's predictions over the frames
  seen (stream ``online``);
- the findings (``findings.md`` / ``findings.csv``, by the rules of :mod:`.findings`): map
  pseudo-labels against test-time adaptation, replay against fine-tuning, every adaptation
  against Frozen, paired by scene.

The scene is the unit throughout: a scene's seeds are averaged first, and a value is the mean
over scenes ± the half-width of its 95% t-interval over scenes (:mod:`.stats`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from scenecl.benchmark.pipeline import measurement
from scenecl.benchmark.pipeline.measurement import ONLINE, ONLINE_TIMINGS, PRED
from scenecl.benchmark.report import findings as findings_module
from scenecl.benchmark.report.cost import job_costs
from scenecl.benchmark.report.findings import FORGETTING_BOUND, INCONCLUSIVE, Claim, Finding
from scenecl.benchmark.report.names import adapts, online_name
from scenecl.benchmark.report.sources import RunData
from scenecl.benchmark.report.stats import LEVEL, t_interval
from scenecl.benchmark.report.tables import (
    AVG,
    METRICS,
    Block,
    ResultTable,
    build_table,
    check_metrics,
    format_cell,
    markdown_table,
    method_order,
    tex_cell,
    tex_escape,
    tex_label,
    tex_table,
)

PREQUENTIAL = Block("Prequential", measurement.PREQUENTIAL, short="Preq.")
TEST = Block("Test", "test")
GENERALIZATION = Block("Generalization", "pretrain_test", short="Gen.")
COMPUTE = Block("Compute per frame", "")  # from the jobs' cost, not a stream
REFERENCE = online_name("pretrained", 0, PRED)  # 1-Pred: Frozen's network, not a strategy
# per-frame cost column → (header, digits)
COMPUTE_COLUMNS = {
    "predict_ms": ("Predict (ms)", 1), "integrate_ms": ("Map (ms)", 1),
    "adapt_ms": ("Adapt (ms)", 1), "steps_per_frame": ("Steps", 2),
    "peak_rss_mb": ("Peak RSS (MB)", 0),
}  # fmt: skip
FROZEN, TENT, COTTA, FT, REPLAY = (online_name(s, 1, PRED) for s in
                                   ("frozen", "tent", "cotta", "finetune", "replay"))


def is_online(run: RunData) -> bool:
    """The run is of the online protocol (its config, or its rows' ``protocol``)."""
    rows = run.metrics["protocol"] if "protocol" in run.metrics.columns else pd.Series([])
    return run.config.get("protocol") == "online" or bool((rows == "online").any())


@dataclass
class OnlineTable:
    """The scores (:class:`ResultTable` of the blocks prequential, test and generalization),
    the compute per frame (one of block :data:`COMPUTE`), and the rows' order."""

    scores: ResultTable
    compute: ResultTable
    rows: list[str]
    still: tuple[str, ...] = ()  # networks that never changed: Frozen's, the reference's

    @property
    def n_scenes(self) -> int:
        return self.scores.n_scenes


def build(df: pd.DataFrame, scenes: list[str] | None = None, title: str = "results",
          source: str = "metrics.csv") -> OnlineTable:
    """The online table of a metrics table (with timings.csv's columns, where read)."""
    df = check_metrics(df, source, online_name)
    # in Gen. the networks that never changed do not compete (as 1-Pred offline)
    pairs = df[["method", "strategy"]].drop_duplicates()
    still = tuple(sorted({m for m, s in pairs.itertuples(index=False) if not adapts(s)}))
    blocks = (replace(PREQUENTIAL, bold_excludes=(REFERENCE,)),
              replace(TEST, bold_excludes=(REFERENCE,)),
              replace(GENERALIZATION, bold_excludes=still))
    scores = build_table(df, blocks, scenes=scenes, title=title, source=source, name=online_name)
    compute = ResultTable(values=compute_values(df), scenes=scores.scenes, blocks=(COMPUTE,),
                          title=title, avg_over_scenes=True)
    return OnlineTable(scores, compute, row_order(scores), still)


def compute_values(df: pd.DataFrame) -> pd.DataFrame:
    """Each job's compute per frame, as a table's values (block, metric, method, row = scene,
    seed, value): the timings' ms per frame, gradient steps per adaptation frame, peak RSS."""
    columns = ["block", "metric", "method", "row", "seed", "value"]
    jobs = job_costs(df, ("grad_steps", "train_frames", "peak_rss_mb", *ONLINE_TIMINGS))
    if jobs.empty:
        return pd.DataFrame(columns=columns)
    method = df[df["kind"] == PRED].drop_duplicates("job").set_index("job")["method"]
    jobs = jobs.assign(method=jobs["job"].map(method), row=jobs["scene"].astype(str),
                       steps_per_frame=jobs["grad_steps"] / jobs["train_frames"])
    long = jobs.melt(["method", "row", "seed"], list(COMPUTE_COLUMNS), "metric", "value")
    return long.assign(block=COMPUTE.name).dropna(subset=["method", "value"])[columns]


def row_order(table: ResultTable) -> list[str]:
    """Strategies in the order the run lists them (their rows' order), the oracles after
    them, then the reference jobs' networks and pseudo-labels."""
    methods = list(dict.fromkeys(table.values["method"]))
    reference = [m for m in methods if table.meta.get(m, (1, ""))[0] == 0]
    oracles = [m for m in methods if m in table.oracles]
    rest = [m for m in methods if m not in reference and m not in oracles]
    return [*rest, *oracles, *method_order(reference, table.meta)]


# -- the table -----------------------------------------------------------------------------------


def _seeds_text(table: ResultTable) -> str:
    seeds = table.seeds
    if len(seeds) == 1:
        return f"seed {seeds[0]}"
    return f"seeds {','.join(map(str, seeds))} averaged within a scene"


def unit_text(table: OnlineTable) -> str:
    """``unit: scene, n = 5; seeds 0,1,2 averaged within a scene``."""
    return f"unit: scene, n = {table.n_scenes}; {_seeds_text(table.scores)}"


def _has_reference(table: OnlineTable) -> bool:
    return any(table.scores.meta.get(m, (1, ""))[0] == 0 for m in table.rows)


def legend(table: OnlineTable) -> str:
    parts = [
        f"Percent; the mean over scenes ± the half-width of its {LEVEL:.0%} t-interval over "
        f"scenes ({unit_text(table)}).",
        "Preq. (prequential): every frame of the stream scored on the prediction made before "
        "the network adapted on it, the stream's pixels pooled; Test: the final network on the "
        "scene's test frames; Gen.: the final network on the pre-training test split.",
        "**Bold**: the best strategy per column (Gen.: of those that adapt"
        + ("; oracles excluded" if table.scores.oracles else "") + ").",
    ]
    if _has_reference(table):
        parts.append(
            f"Reference jobs: {REFERENCE}, the pre-trained network ({FROZEN}'s, on Test and "
            "Gen.); 1-Pse and GT-Pse: its predictions and the ground truth fused in a map of "
            "all adaptation frames at once, rendered at the test poses.")
    return " ".join(parts)


COMPUTE_LEGEND = (
    "Per frame of the stream, the mean over scenes ± the half-width of its 95% t-interval: "
    "milliseconds to predict the frame, to fuse it in the map (strategies that train on map "
    "pseudo-labels) and to adapt (from timings.csv: they depend on the machine); Steps: "
    "gradient steps per adaptation frame; Peak RSS: the job's peak memory (MB; jobs that share "
    "a process share its peak)."
)


def _score_columns(table: OnlineTable) -> list[tuple[Block, str]]:
    return [(b, metric) for b in table.scores.blocks for metric in METRICS]


def _compute_columns(table: OnlineTable) -> list[str]:
    """The per-frame columns with a value (no Map column in a run without map strategies)."""
    have = set(table.compute.values["metric"])
    return [c for c in COMPUTE_COLUMNS if c in have]


def _score_text(table: OnlineTable, block: Block, metric: str, method: str) -> str:
    c = table.scores.cell(metric, block, method, AVG)
    text = format_cell(c)
    return f"**{text}**" if c and c[2] == "bold" else text


def to_markdown(table: OnlineTable, heading_level: int = 3) -> str:
    h = "#" * heading_level
    header = ["Strategy", *(f"{b.short or b.name} {METRICS[m]}" for b, m in _score_columns(table))]
    rows = [[table.scores.header(m), *(_score_text(table, b, metric, m)
                                       for b, metric in _score_columns(table))]
            for m in table.rows]  # fmt: skip
    text = f"{h} Scores (%)\n\n" + markdown_table(header, rows, "l" + "r" * (len(header) - 1))
    text += "\n" + legend(table) + "\n"
    if table.scores.notes:
        text += "\n" + "\n".join(f"- {n}" for n in table.scores.notes) + "\n"
    cols = _compute_columns(table)
    methods = [m for m in table.rows if m in set(table.compute.values["method"])
               and table.scores.meta.get(m, (1, ""))[0] != 0]  # the reference does not adapt
    if cols and methods:
        header = ["Strategy", *(COMPUTE_COLUMNS[c][0] for c in cols)]
        rows = [[table.scores.header(m), *(format_cell(table.compute.cell(
            c, COMPUTE, m, AVG), COMPUTE_COLUMNS[c][1]) for c in cols)] for m in methods]
        text += (f"\n{h} {COMPUTE.name}\n\n" + markdown_table(header, rows, "l" + "r" * len(cols))
                 + "\n" + COMPUTE_LEGEND + "\n")
    return text


def _unmarked(cell):
    """A cost cell without the mark a table gives its largest value (less is better here)."""
    return None if cell is None else (*cell[:2], "")


def to_latex(table: OnlineTable, label: str | None = None) -> str:
    """A ``table*`` fragment: the scores, then the compute per frame. Needs booktabs."""
    score_cols, cols = _score_columns(table), _compute_columns(table)
    ncol = 1 + len(score_cols) + len(cols)
    groups, first = [], 2
    for b in table.scores.blocks:
        groups.append((b.name, first, first + len(METRICS) - 1))
        first += len(METRICS)
    if cols:
        groups.append(("Per frame", first, ncol))
    top = [""] + [rf"\multicolumn{{{z - a + 1}}}{{c}}{{{tex_escape(t)}}}" for t, a, z in groups]
    second = ["Strategy", *(METRICS[m] for _, m in score_cols),
              *(tex_escape(COMPUTE_COLUMNS[c][0]) for c in cols)]
    lines = [
        " & ".join(top) + r" \\",
        " ".join(rf"\cmidrule(lr){{{a}-{z}}}" for _, a, z in groups),
        " & ".join(second) + r" \\ \midrule",
    ]
    reference_started = False
    for m in table.rows:
        if table.scores.meta.get(m, (1, ""))[0] == 0 and not reference_started:
            reference_started = True
            lines[-1] += r" \midrule"
        cells = [tex_escape(table.scores.header(m)),
                 *(tex_cell(table.scores.cell(metric, b, m, AVG)) for b, metric in score_cols),
                 *(tex_cell(_unmarked(table.compute.cell(c, COMPUTE, m, AVG)),
                            COMPUTE_COLUMNS[c][1]) if not reference_started else "--"
                   for c in cols)]
        lines.append(" & ".join(cells) + r" \\")
    lines[-1] += r" \bottomrule"
    caption = (
        f"Online adaptation, run {tex_escape(table.scores.title)}: prequential accuracy and mIoU "
        "(each frame predicted before the network adapted on it), the final network on each "
        "scene's test frames and on the pre-training test split (Generalization), in percent, "
        "and the compute per frame of the stream. "
        + tex_escape(f"Mean over scenes ± the half-width of its 95% t-interval "
                     f"({unit_text(table)}).") + " In bold the best strategy per column."
    )
    return tex_table("booktabs", "l" + "r" * (ncol - 1), lines, caption,
                     label or tex_label(table.scores.title, "-online"))


def to_csv(table: OnlineTable, path: str | Path | None = None) -> pd.DataFrame:
    """The table as plain numbers: one line per strategy and row (each scene: the mean over its
    seeds; AVG: the mean over scenes), a column per block:metric and per-frame cost, and
    ``…:ci95`` columns, AVG's 95% t half-width over scenes."""
    recs = []
    for m in table.rows:
        for row in table.scores.rows:
            rec: dict = {"strategy": table.scores.header(m), "scene": row}
            cells = [(f"{b.name}:{metric}", table.scores.cell(metric, b, m, row))
                     for b, metric in _score_columns(table)]
            cells += [(c, table.compute.cell(c, COMPUTE, m, row)) for c in _compute_columns(table)]
            for key, c in cells:
                rec[key] = round(c[0], 4) if c else np.nan
                rec[f"{key}:ci95"] = round(c[1], 4) if c and row == AVG else np.nan
            recs.append(rec)
    out = pd.DataFrame(recs)
    if path is not None:
        out.to_csv(path, index=False)
    return out


# -- the curves ----------------------------------------------------------------------------------


@dataclass
class Curves:
    """Per strategy, the score of the chunks over the frames seen: columns x (the step), mean
    (over scenes), lo and hi (its 95% t-interval over scenes); only steps every scene has."""

    lines: dict[str, pd.DataFrame]
    scenes: int
    longest: int  # the longest scene's stream (frames)

    @property
    def last(self) -> int:
        """The last step drawn."""
        return max((int(d["x"].max()) for d in self.lines.values() if not d.empty), default=0)

    def caption(self) -> str:
        cut = ("" if self.last == self.longest else
               f"; drawn only where every scene's stream has the step: up to {self.last} (the "
               f"longest stream has {self.longest} frames)")
        return (f"x: frames seen at a chunk's end (not normalised by the stream's length){cut}"
                ". Line: the mean "
                f"over the {self.scenes} scenes of the chunk's accuracy (a scene's seeds "
                f"averaged first); band: its {LEVEL:.0%} t-interval over scenes (unit: scene, "
                f"n = {self.scenes}).")


def stream_curves(df: pd.DataFrame, order: list[str], metric: str = "accuracy") -> Curves | None:
    """The curves of ``df``'s stream ``online`` (checked rows, online names) for the methods
    in ``order``; None without such rows. A chunk without a labelled pixel has no score."""
    d = df[(df["stream"] == ONLINE) & (df["kind"] == PRED)].copy()
    d["step"] = pd.to_numeric(d["step"], errors="coerce")
    if "pixels" in d.columns:
        d = d[pd.to_numeric(d["pixels"], errors="coerce") > 0]
    d = d.dropna(subset=["step", metric])
    if d.empty:
        return None
    per_scene = d.groupby(["method", "scene", "step"])[metric].mean().mul(100.0)
    lines = {}
    for m in (m for m in order if m in per_scene.index.get_level_values("method")):
        wide = per_scene.loc[m].unstack("scene").dropna()  # the steps every scene has
        ci = np.array([t_interval(v) for v in wide.to_numpy()]).reshape(-1, 2)
        lines[m] = pd.DataFrame({"x": wide.index.to_numpy(int), "mean": wide.mean(axis=1),
                                 "lo": ci[:, 0], "hi": ci[:, 1]})
    return Curves(lines, scenes=int(d["scene"].nunique()), longest=int(d["step"].max()))


# -- findings ------------------------------------------------------------------------------------


def _beats(a: str, b: str, block: Block = PREQUENTIAL, why: str = "") -> Claim:
    label = "prequential" if block is PREQUENTIAL else block.short or block.name
    return Claim(f"{a} beats {b} in {label} accuracy{why}", "greater", a, b, block, "accuracy")


# fixed before any result: map pseudo-labels against test-time adaptation, replay against
# fine-tuning (and its forgetting), every adaptation against no adaptation
CLAIMS = (
    _beats(REPLAY, TENT), _beats(REPLAY, COTTA), _beats(FT, TENT), _beats(FT, COTTA),
    _beats(REPLAY, FT), _beats(REPLAY, FT, GENERALIZATION, " (forgets less)"),
    Claim(f"{REPLAY} forgets little: Gen. accuracy {REPLAY} − {FROZEN} > {FORGETTING_BOUND:g}",
          "above", REPLAY, FROZEN, GENERALIZATION, "accuracy", FORGETTING_BOUND),
    _beats(TENT, FROZEN), _beats(COTTA, FROZEN), _beats(FT, FROZEN), _beats(REPLAY, FROZEN),
)  # fmt: skip


def claims(table: OnlineTable) -> list[Claim]:
    """:data:`CLAIMS`, and every other strategy that adapts against Frozen."""
    named = {x for c in CLAIMS for x in (c.a, c.b)}
    others = [m for m in table.rows
              if m not in named and m not in table.scores.oracles and m not in table.still]
    return [*CLAIMS, *(_beats(m, FROZEN) for m in others)]


def findings(table: OnlineTable) -> list[Finding]:
    return [findings_module.tested(table.scores, c) for c in claims(table)]


def comparisons(table: OnlineTable) -> list[tuple[str, str, Block]]:
    """The findings' pairs, for the paired statistics (both metrics, Holm over them)."""
    return list(dict.fromkeys((c.a, c.b, c.block) for c in claims(table) if c.b is not None))


def findings_markdown(rows: list[Finding], table: OnlineTable) -> str:
    intro = (
        f"Claims about online adaptation tested on this run, paired by scene ({unit_text(table)}"
        "). Measured: the mean over scenes of A − B in points, with its paired 95% t-interval. "
        "Verdicts by the fixed rules of scenecl.benchmark.report.findings: A beats B is "
        "reproduced when the whole interval lies above 0 and not reproduced when it lies at or "
        "below 0; a bound (forgets little) the same with the bound in place of 0; otherwise "
        f"{INCONCLUSIVE}. A claim whose strategies this run did not run has n = 0.\n\n"
    )
    return intro + findings_module.rows_markdown(rows, with_paper=False)
