"""The paper's results table (tab:verify) from ``metrics.csv``: cells, marks, and its Markdown,
LaTeX and CSV renderings.

A table has one row per scene plus ``AVG`` and, per metric (accuracy, mIoU), column blocks:
*Adaptation* (each scene's test frames, stream ``test``) and *Generalization* (the pre-training
test split, stream ``pretrain_test``). Values are percentages. A scene's cell is the mean over
seeds (± their sample std with several seeds). The scene is the statistical unit: the AVG row is
the mean over scenes of those seed means, ± the half-width of its 95% t-interval over scenes.

Marks, per row and block, compared at the displayed precision (ties are all marked):
**bold** = best network (Pred/FT/URMA/other strategies; in Generalization the un-adapted 1-Pred,
the reference every adapted network is measured against, does not compete — as in the paper;
oracles trained with ground truth, e.g. GT-FT (oracle), never do); underline = best pseudo-label
(GT-Pse, the upper bound, does not compete). A mark needs at least two competitors.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from scenecl.benchmark.errors import UserError
from scenecl.benchmark.home import project_path
from scenecl.benchmark.pipeline.measurement import PRETRAINED, PSE
from scenecl.benchmark.report.names import (
    UPPER_BOUND,
    Namer,
    display_name,
    from_legacy,
    is_oracle,
    oracle_labels,
    with_display_names,
)


@dataclass(frozen=True)
class Block:
    name: str
    stream: str
    short: str = ""  # Markdown header prefix (Markdown has no grouped headers)
    bold_excludes: tuple[str, ...] = ()


ADAPTATION = Block("Adaptation", "test")
GENERALIZATION = Block("Generalization", "pretrain_test", short="Gen.", bold_excludes=("1-Pred",))
# with the labelling networks (k-Pred) next to their pseudo-labels (k-Pse)
PSEUDO_LABELS = Block("Pseudo-labels on the adaptation frames", "adapt")
PAPER_BLOCKS = (ADAPTATION, GENERALIZATION)

METRICS = {"accuracy": "accuracy", "miou": "mIoU"}  # metrics.csv column → the paper's label
AVG = "AVG"
# The paper's column order; other methods follow (by round, networks first), then the oracles
# (upper bounds, trained on ground truth) and GT-Pse last.
PAPER_ORDER = (
    "1-Pred", "1-Pse", "URMA", "URMA (last)", "2-FT", "3-FT", "2-Pred", "2-Pse", "3-Pred", "3-Pse",
)  # fmt: skip
REQUIRED_COLUMNS = ("seed", "scene", "strategy", "round", "kind", "selection", "stream",
                    "accuracy", "miou")
DIGITS = 1

Meta = dict[str, tuple[int, str]]  # display name → (round, kind) of what it measures


def method_meta(df: pd.DataFrame) -> Meta:
    """Round and kind of every display name in checked rows (:func:`check_metrics`)."""
    d = df[["method", "round", "kind"]].drop_duplicates("method")
    return {str(m): (int(r), str(k)) for m, r, k in d.itertuples(index=False, name=None)}


def method_order(methods, meta: Meta, oracles=()) -> list[str]:
    """The paper's columns in its order, then the others by round (networks first), the
    ``oracles`` after them, GT-Pse last."""

    def key(m: str):
        if m == UPPER_BOUND:
            return (3, 0, 0, m)
        if m in oracles:
            return (2, 0, 0, m)
        if m in PAPER_ORDER:
            return (0, PAPER_ORDER.index(m), 0, m)
        round, kind = meta.get(m, (99, ""))
        return (1, round + 1, int(kind == PSE), m)

    return sorted(set(methods), key=key)


def _no_rows(source: str) -> str:
    """What an empty metrics table means: from the run's job records when ``scenecl run`` wrote
    it (``config.yaml`` beside it names the runs folder), else that no run filled it."""
    import json

    import yaml

    path = Path(source)
    config = path.parent / "config.yaml"
    if not (path.is_file() and config.is_file()):
        return (f"{source} has no rows: it was not written by a finished `scenecl run` (no "
                "config.yaml beside it); run `scenecl run` to fill it")
    try:
        runs_dir = (yaml.safe_load(config.read_text()) or {}).get("runs_dir", "runs")
    except (OSError, yaml.YAMLError):
        runs_dir = "runs"
    jobs = project_path(runs_dir) / path.parent.name / "jobs"
    records = sorted(jobs.glob("*.json"))
    issues: dict[str, int] = {}
    for r in records:
        try:
            for counts in (json.loads(r.read_text()).get("data_issues") or {}).values():
                for k, v in counts.items():
                    issues[k] = issues.get(k, 0) + int(v)
        except (OSError, ValueError, AttributeError, TypeError):
            continue
    data = "; their data: " + ", ".join(f"{k} {v}" for k, v in sorted(issues.items())) \
        if issues else ""
    return (f"{source} has no rows although `scenecl run` wrote it: the run's {len(records)} job "
            f"record(s) in {jobs} hold no measurement{data}. Rerun the same `scenecl run` "
            "command with --force to redo its jobs")


def check_metrics(df: pd.DataFrame, source: str = "metrics.csv",
                  name: Namer = display_name) -> pd.DataFrame:
    """Validate and normalise a metrics table (types, string scene names), with ``method``
    columns made by ``name`` (:mod:`.names`)."""
    df = from_legacy(df)
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise UserError(
            f"{source}: missing column(s) {', '.join(missing)}; it must have the columns that "
            "`scenecl run` writes (scenecl.benchmark.pipeline.measurement.COLUMNS). Regenerate "
            "it with `scenecl run`"
        )
    if df.empty:
        raise UserError(_no_rows(source))
    df = df.copy()
    df["round"] = pd.to_numeric(df["round"], errors="coerce")
    if df["round"].isna().any():
        raise UserError(f"{source}: column round must be an integer in every row")
    df["round"] = df["round"].astype(int)
    for c in ("scene", "stream", "eval_scene", "selection", "strategy", "kind"):
        if c in df.columns:
            df[c] = df[c].astype("string").str.strip()
    for c in ("accuracy", "miou"):
        df[c] = pd.to_numeric(df[c], errors="coerce")
        bad = df[c].notna() & ~df[c].between(0.0, 1.0)
        if bad.any():
            raise UserError(
                f"{source}: column {c} must be a fraction in [0, 1]; row {int(bad.idxmax()) + 2} "
                f"has {df.loc[bad.idxmax(), c]}"
            )
    df["seed"] = pd.to_numeric(df["seed"], errors="coerce")
    if df["seed"].isna().any():
        raise UserError(f"{source}: column seed must be an integer in every row")
    df["seed"] = df["seed"].astype(int)
    return with_display_names(df, name)


@dataclass
class ResultTable:
    """Cells of the results table. ``values``: one value (%) per block, metric, method, row
    (scene or AVG) and seed. ``cells``: their mean, std (NaN with one seed), n and mark."""

    values: pd.DataFrame
    scenes: list[str]
    blocks: tuple[Block, ...]
    frames: dict[str, tuple[float, float]] = field(default_factory=dict)
    display: dict[str, str] = field(default_factory=dict)  # method → header text
    meta: Meta = field(default_factory=dict)
    oracles: frozenset[str] = frozenset()  # networks trained on ground truth: no competitors
    notes: list[str] = field(default_factory=list)
    title: str = "results"
    # AVG from the scene rows, ± its 95% t half-width over scenes; False keeps given AVG values
    # (the paper's published table)
    avg_over_scenes: bool = False
    cells: pd.DataFrame = field(init=False)

    def __post_init__(self):
        g = self.values.groupby(["block", "metric", "method", "row"], sort=False)["value"]
        cells = g.agg(mean="mean", std="std", n="count").reset_index()
        if self.avg_over_scenes:
            cells = _scene_level_avg(cells)
        cells["mark"] = _marks(cells, self.blocks, self.is_pse, self.oracles)
        self.cells = cells.set_index(["metric", "block", "method", "row"]).sort_index()

    @property
    def seeds(self) -> list[int]:
        return sorted(self.values["seed"].unique().tolist())

    @property
    def rows(self) -> list[str]:
        return [*self.scenes, AVG]

    def is_pse(self, method: str) -> bool:
        """Pseudo-labels (rendered from a map), not a network."""
        return self.meta.get(method, (0, ""))[1] == PSE

    def methods(self, block: Block) -> list[str]:
        return method_order(self.values.loc[self.values["block"] == block.name, "method"],
                            self.meta, self.oracles)

    @property
    def columns(self) -> list[tuple[Block, str]]:
        return [(b, m) for b in self.blocks for m in self.methods(b)]

    @property
    def n_scenes(self) -> int:
        return len(self.scenes)

    def cell(self, metric: str, block: Block | str, method: str, row: str):
        """(mean, spread, mark) or None where there is no value. The spread is the std over
        seeds in a scene's row and, in AVG, the 95% t half-width over scenes (with
        ``avg_over_scenes``)."""
        name = block.name if isinstance(block, Block) else block
        key = (metric, name, method, row)
        if key not in self.cells.index:
            return None
        c = self.cells.loc[key]
        return float(c["mean"]), float(c["std"]), str(c["mark"])

    def header(self, method: str) -> str:
        return self.display.get(method, method)


def _scene_level_avg(cells: pd.DataFrame) -> pd.DataFrame:
    """AVG cells as the mean of the scene cells (each a mean over seeds), with the half-width of
    the 95% t-interval over scenes as their spread and the number of scenes as n."""
    from scipy import stats as scipy_stats

    scenes = cells[cells["row"] != AVG]
    g = scenes.groupby(["block", "metric", "method"], sort=False)["mean"]
    avg = g.agg(mean="mean", sd="std", n="count").reset_index()
    t = scipy_stats.t.ppf(0.975, (avg["n"] - 1).clip(lower=1))
    avg["std"] = np.where(avg["n"] >= 2, t * avg["sd"] / np.sqrt(avg["n"]), np.nan)
    avg = avg.drop(columns="sd").assign(row=AVG)[cells.columns]
    return pd.concat([scenes, avg], ignore_index=True)


def _marks(cells: pd.DataFrame, blocks: tuple[Block, ...], is_pse_method,
           oracles=()) -> pd.Series:
    excluded = {(b.name, m) for b in blocks for m in b.bold_excludes}
    is_pse = pd.Series([is_pse_method(m) for m in cells["method"]], index=cells.index, dtype=bool)
    is_ref = pd.Series(
        [(b, m) in excluded or m in oracles
         for b, m in zip(cells["block"], cells["method"], strict=True)],
        index=cells.index,
    )
    shown = cells["mean"].map(lambda v: float(f"{v:.{DIGITS}f}"))  # compare what is displayed
    mark = pd.Series("", index=cells.index, dtype=object)
    for name, eligible in (
        ("bold", ~is_pse & ~is_ref),
        ("underline", is_pse & (cells["method"] != UPPER_BOUND)),
    ):
        ok = eligible & cells["mean"].notna()
        v = shown[ok]
        g = v.groupby([cells.loc[ok, "block"], cells.loc[ok, "metric"], cells.loc[ok, "row"]])
        best = (v == g.transform("max")) & (g.transform("size") >= 2)
        mark[best[best].index] = name
    return mark


def build_table(
    df: pd.DataFrame,
    blocks: tuple[Block, ...] = PAPER_BLOCKS,
    scenes: list[str] | None = None,
    title: str = "results",
    source: str = "metrics.csv",
    name: Namer = display_name,
) -> ResultTable:
    """The table of ``metrics.csv`` rows (fractions) in ``blocks``; ``scenes`` fixes the row
    order (default: order of appearance). In the sequential protocol, a scene's Adaptation
    cell is its score right after it was trained on (rows with ``eval_scene == scene``).
    ``name`` makes the methods' names (:mod:`.names`)."""
    df = check_metrics(df, source, name)
    notes: list[str] = []
    parts = []
    for b in blocks:
        s = df[df["stream"] == b.stream]
        if b.stream == "test" and "eval_scene" in s.columns:
            s = s[s["eval_scene"].isna() | (s["eval_scene"] == s["scene"])]
        for metric in METRICS:
            parts.append(
                pd.DataFrame({
                    "block": b.name, "metric": metric, "method": s["method"].astype(str),
                    "row": s["scene"].astype(str), "seed": s["seed"], "value": 100.0 * s[metric],
                })  # fmt: skip
            )
    values = pd.concat(parts, ignore_index=True).dropna(subset=["value"])
    if values.empty:
        streams = ", ".join(b.stream for b in blocks)
        raise UserError(f"{source}: no rows with stream in ({streams}); nothing to tabulate")
    keys = ["block", "metric", "method", "row", "seed"]
    dup = values.duplicated(keys, keep=False)
    if dup.any():
        names = sorted(set(values.loc[dup, "method"]))
        notes.append(f"several rows per scene and seed for {', '.join(names)}: averaged")
        values = values.groupby(keys, as_index=False, sort=False)["value"].mean()

    present = list(dict.fromkeys(values["row"]))
    order = [s for s in (scenes or []) if s in present]
    order += [s for s in present if s not in order]
    values = values[values["row"].isin(order)]

    per_seed = values.groupby(["block", "metric", "method", "seed"], sort=False)["value"]
    avg = per_seed.agg(value="mean", n_scenes="count").reset_index()
    partial = avg[avg["n_scenes"] < len(order)]
    for m in sorted(set(partial["method"])):
        notes.append(f"AVG of {m} is over fewer than the {len(order)} scenes (missing results)")
    avg = avg.drop(columns="n_scenes").assign(row=AVG)
    values = pd.concat([values, avg], ignore_index=True)

    trained_on_gt = [s for s in df["strategy"].dropna().unique() if is_oracle(s)]
    rows = df.loc[df["strategy"].isin(trained_on_gt) & df["method"].isin(values["method"]),
                  ["method", "strategy"]].drop_duplicates()
    trained_on = {str(m): oracle_labels(s) for m, s in rows.itertuples(index=False)}
    oracles = frozenset(trained_on)
    for m in sorted(oracles):
        notes.append(f"{m}: trained on {trained_on[m]}, an upper bound rather than a competing "
                     "method (never bold)")
    display = {}
    if "selection" in df.columns:
        oracle = df.loc[df["selection"].fillna("").str.startswith("oracle"), "method"]
        for m in sorted(set(oracle.astype(str)) & set(values["method"]) - oracles):
            display[m] = f"{m} (oracle)"
            notes.append(
                f"{m} (oracle): the best of its epochs chosen on the test frames (as in the "
                "paper), an advantage the other methods do not get"
            )
    return ResultTable(
        values=values, scenes=order, blocks=blocks, frames=frame_counts(df), display=display,
        meta=method_meta(df), oracles=oracles, notes=notes, title=title, avg_over_scenes=True,
    )  # fmt: skip


def frame_counts(df: pd.DataFrame) -> dict[str, tuple[float, float]]:
    """Train/test frame counts per scene, from the reference (1-Pred) rows where present."""
    if "train_frames" not in df.columns or "test_frames" not in df.columns:
        return {}
    d = df[["scene", "strategy", "train_frames", "test_frames"]].copy()
    for c in ("train_frames", "test_frames"):
        d[c] = pd.to_numeric(d[c], errors="coerce")
    d = d.dropna(subset=["train_frames", "test_frames"])
    d["ref"] = d["strategy"] != PRETRAINED  # False sorts first
    d = d.sort_values("ref", kind="stable").drop_duplicates("scene")
    return {
        str(s): (float(a), float(b))
        for s, a, b in zip(d["scene"], d["train_frames"], d["test_frames"], strict=True)
    }


# -- formatting --------------------------------------------------------------------------------


def format_number(v: float, digits: int = DIGITS) -> str:
    return "–" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def format_cell(cell, digits: int = DIGITS) -> str:
    if cell is None or not np.isfinite(cell[0]):
        return "–"
    mean, std, _ = cell
    return format_number(mean, digits) + (f" ± {std:.{digits}f}" if np.isfinite(std) else "")


def _frames_text(table: ResultTable, row: str) -> tuple[str, str]:
    f = table.frames.get(row)
    return ("-", "-") if f is None else (f"{f[0]:.0f}", f"{f[1]:.0f}")


def markdown_table(header: list[str], rows: list[list[str]], align: str | None = None) -> str:
    """A GitHub Markdown table; ``align`` is one character per column, ``l`` or ``r``."""
    align = align or "l" * len(header)
    rule = ["---:" if a == "r" else ":---" for a in align]
    lines = [header, rule, *rows]
    return "\n".join("| " + " | ".join(cells) + " |" for cells in lines) + "\n"


def spread_text(table: ResultTable) -> str:
    """What the ± of the scene rows and of AVG are, with the unit and n."""
    seeds = table.seeds
    rows = (f"a scene's cell is the mean ± std over its {len(seeds)} seeds"
            if len(seeds) > 1 else f"seed {seeds[0]}")
    if not table.avg_over_scenes:
        return rows
    return (f"{rows}; AVG: mean over the {table.n_scenes} scenes ± the half-width of its 95% "
            f"t-interval (unit: scene, n = {table.n_scenes})")


def legend(table: ResultTable) -> str:
    parts = [f"Percent; {spread_text(table)}."]
    names = {b.name for b in table.blocks}
    if ADAPTATION.name in names:
        parts.append("Adaptation: each scene's test frames.")
    if GENERALIZATION.name in names:
        parts.append("Gen.: the pre-training test split.")
    pse = np.array([table.is_pse(m) for m in table.values["method"]], dtype=bool)
    if (~pse).any():
        parts.append("**Bold**: best network per row (Gen.: best adapted network"
                     + ("; oracles excluded" if table.oracles else "") + ").")
    if pse.any():
        parts.append("<u>Underlined</u>: best pseudo-label (GT-Pse, the upper bound, excluded).")
    return " ".join(parts)


def to_markdown(table: ResultTable, heading_level: int = 3) -> str:
    out = []
    h = "#" * heading_level
    for metric, label in METRICS.items():
        header = ["Scene", "Train", "Test"]
        header += [f"{b.short} {table.header(m)}".strip() for b, m in table.columns]
        rows = []
        for row in table.rows:
            cells = [f"**{row}**" if row == AVG else row, *_frames_text(table, row)]
            for b, m in table.columns:
                c = table.cell(metric, b, m, row)
                text = format_cell(c)
                if c and c[2] == "bold":
                    text = f"**{text}**"
                elif c and c[2] == "underline":
                    text = f"<u>{text}</u>"
                cells.append(text)
            rows.append(cells)
        align = "lrr" + "r" * len(table.columns)
        out.append(f"{h} {label} (%)\n\n" + markdown_table(header, rows, align))
    text = "\n".join(out) + "\n" + legend(table) + "\n"
    if table.notes:
        text += "\n" + "\n".join(f"- {n}" for n in table.notes) + "\n"
    return text


def to_csv(table: ResultTable, path: str | Path | None = None) -> pd.DataFrame:
    """The table as plain numbers: one line per metric and row, a column per block:method
    (``…:std`` columns, the std over seeds of a scene's row, when there are several seeds, and
    ``…:ci95``, the AVG row's 95% t half-width over scenes)."""
    several = len(table.seeds) > 1
    recs = []
    for metric in METRICS:
        for row in table.rows:
            f = table.frames.get(row, (np.nan, np.nan))
            rec = {"metric": metric, "scene": row, "train_frames": f[0], "test_frames": f[1]}
            for b, m in table.columns:
                c = table.cell(metric, b, m, row)
                rec[f"{b.name}:{m}"] = round(c[0], 4) if c else np.nan
                spread = round(c[1], 4) if c else np.nan
                if several:
                    rec[f"{b.name}:{m}:std"] = np.nan if row == AVG else spread
                if table.avg_over_scenes:
                    rec[f"{b.name}:{m}:ci95"] = spread if row == AVG else np.nan
            recs.append(rec)
    out = pd.DataFrame(recs)
    out[["train_frames", "test_frames"]] = out[["train_frames", "test_frames"]].astype("Int64")
    if path is not None:
        out.to_csv(path, index=False)
    return out


# -- LaTeX -------------------------------------------------------------------------------------

_TEX_SPECIAL = {
    "\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
    "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
}  # fmt: skip


def tex_escape(text: str) -> str:
    return "".join(_TEX_SPECIAL.get(ch, ch) for ch in str(text))


def tex_cell(cell, digits: int = DIGITS) -> str:
    if cell is None or not np.isfinite(cell[0]):
        return "--"
    mean, std, mark = cell
    text = format_number(mean, digits)
    if mark == "bold":
        text = rf"\textbf{{{text}}}"
    elif mark == "underline":
        text = rf"\underline{{{text}}}"
    if np.isfinite(std):
        text += rf"{{\scriptsize$\pm${std:.{digits}f}}}"
    return text


def _tex_layout(table: ResultTable) -> tuple[list[str], list[tuple]]:
    """Column spec and slots, as in the paper: block label, Scene, Train, Test, then per block
    a spacer column and the methods (Adaptation with a spacer between methods)."""
    spec = ["c", "l", "r", "r"]
    slots: list[tuple] = [("label",), ("scene",), ("train",), ("test",)]
    for i, b in enumerate(table.blocks):
        spec.append("c")
        slots.append(("spacer",))
        for j, m in enumerate(table.methods(b)):
            if i == 0 and j > 0:
                spec.append("c")
                slots.append(("spacer",))
            spec.append("r")
            slots.append(("method", b, m))
    return spec, slots


def to_latex(table: ResultTable, caption: str | None = None, label: str | None = None) -> str:
    """A ``table*`` fragment in the paper's layout. Needs booktabs, multirow, graphicx."""
    spec, slots = _tex_layout(table)
    ncol = len(spec)
    groups = [("Frames", 3, 4)]  # (title, first, last), 1-based columns
    for b in table.blocks:
        idx = [k + 1 for k, s in enumerate(slots) if s[0] == "method" and s[1] == b]
        if idx:
            groups.append((b.name, idx[0], idx[-1]))

    top = [""] * ncol
    skip: set[int] = set()
    for title, a, z in groups:
        top[a - 1] = rf"\multicolumn{{{z - a + 1}}}{{c}}{{{tex_escape(title)}}}"
        skip.update(range(a, z))  # columns merged into the multicolumn
    top = [c for k, c in enumerate(top) if k not in skip]
    names = {"label": "", "scene": "Scene", "train": "Train", "test": "Test", "spacer": ""}
    second = [tex_escape(table.header(s[2])) if s[0] == "method" else names[s[0]] for s in slots]

    lines = [
        " & ".join(top) + r" \\",
        " ".join(rf"\cmidrule{{{a}-{z}}}" for _, a, z in groups),
        " & ".join(second) + r" \\ \midrule",
    ]
    for k, (metric, name) in enumerate(METRICS.items()):
        for r, row in enumerate(table.rows):
            cells = []
            for s in slots:
                kind = s[0]
                if kind == "label":
                    cells.append(
                        rf"\multirow{{{len(table.rows)}}}{{*}}{{\rotatebox{{90}}{{{name}}}}}"
                        if r == 0 else ""
                    )
                elif kind == "scene":
                    cells.append(r"\textbf{AVG}" if row == AVG else tex_escape(row))
                elif kind in ("train", "test"):
                    cells.append(_frames_text(table, row)[kind == "test"])
                elif kind == "spacer":
                    cells.append("")
                else:
                    cells.append(tex_cell(table.cell(metric, s[1], s[2], row)))
            end = r" \\"
            if row == table.rows[-2]:
                end += rf" \cmidrule{{2-{ncol}}}"
            elif row == AVG:
                end += r" \midrule" if k < len(METRICS) - 1 else r" \bottomrule"
            lines.append(" & ".join(cells) + end)
    caption = caption or (
        f"Segmentation results of run {tex_escape(table.title)}: accuracy (top) and mIoU "
        "(bottom) in percent, on each scene's test frames (Adaptation) and on the pre-training "
        "test split (Generalization). In bold the best network, underlined the best generated "
        "pseudo-label (GT-Pse is the upper bound)."
        + " " + tex_escape(spread_text(table)[0].upper() + spread_text(table)[1:]) + "."
        + "".join(" " + tex_escape(n) + "." for n in table.notes if "oracle" in n)
    )
    return tex_table("booktabs,multirow,graphicx", "".join(spec), lines, caption,
                     label or tex_label(table.title), stretch=True)


def tex_label(title: str, suffix: str = "") -> str:
    return "tab:" + re.sub(r"[^A-Za-z0-9-]", "-", title) + suffix


def tex_table(packages: str, spec: str, rows: list[str], caption: str, label: str,
              stretch: bool = False) -> str:
    """A ``table*`` fragment around a booktabs tabular of ``rows`` (from the header on), in the
    reports' shared layout."""
    lines = [
        f"% generated by `scenecl report`; needs \\usepackage{{{packages}}}",
        r"\begin{table*}[t]",
        r"\centering",
        r"\setlength{\tabcolsep}{3pt}",
        *([r"\renewcommand{\arraystretch}{1.2}"] if stretch else []),
        r"\footnotesize",
        rf"\begin{{tabular}}{{{spec}}}\toprule",
        *rows,
        r"\end{tabular}",
        rf"\caption{{{caption}}}",
        rf"\label{{{label}}}",
        r"\end{table*}",
    ]
    return "\n".join(lines) + "\n"
