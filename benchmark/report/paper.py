"""The published numbers of the paper's Table tab:verify (Frey et al., RA-L 2022), as data, and
a side-by-side comparison with a run on ScanNet.

Transcribed from the LaTeX source: ScanNet scenes 1-5 (scene0000-scene0004), percentages with
one decimal. The paper's URMA is its best of 10 epochs chosen on the test frames (an oracle).
Only the numbers are transcribed; the bold/underline marks are recomputed by our rules (the
paper's own marks are not always on the row maximum, e.g. Generalization mIoU of scene 4).
"""

from __future__ import annotations

import pandas as pd

from scenecl.benchmark.pipeline.measurement import PRED, PSE
from scenecl.benchmark.report.tables import (
    ADAPTATION,
    AVG,
    GENERALIZATION,
    METRICS,
    PAPER_BLOCKS,
    ResultTable,
    format_cell,
    markdown_table,
)

ADAPTATION_METHODS = (
    "1-Pred", "1-Pse", "URMA", "2-FT", "2-Pred", "2-Pse", "3-Pred", "3-Pse", "GT-Pse",
)  # fmt: skip
GENERALIZATION_METHODS = ("1-Pred", "URMA", "2-FT", "2-Pred", "3-Pred")
# (round, kind) of the published columns: what each measures
META = {"1-Pred": (0, PRED), "1-Pse": (0, PSE), "URMA": (1, PRED), "2-FT": (1, PRED),
        "2-Pred": (1, PRED), "2-Pse": (1, PSE), "3-Pred": (2, PRED), "3-Pse": (2, PSE),
        "GT-Pse": (0, PSE)}
SCENES = ("1", "2", "3", "4", "5")
FRAMES = {"1": (1415, 352), "2": (227, 57), "3": (997, 249), "4": (381, 96), "5": (75, 18)}

# metric, row, the ADAPTATION_METHODS columns | the GENERALIZATION_METHODS columns
PUBLISHED = """
accuracy 1   61.7 66.1 62.8 66.9 66.9 68.6 67.1 68.0 94.8 | 60.7 54.5 47.3 59.5 58.3
accuracy 2   52.4 50.1 53.9 55.8 59.4 52.4 52.1 51.2 94.8 | 60.7 51.9 44.9 59.4 58.5
accuracy 3   38.3 40.5 37.0 39.8 41.1 41.9 41.0 40.8 93.6 | 60.7 55.6 42.4 59.9 58.0
accuracy 4   66.1 78.1 62.9 74.9 75.2 76.5 74.8 75.9 97.2 | 60.7 51.5 40.2 58.6 58.1
accuracy 5   38.8 39.6 36.6 40.2 40.4 49.0 39.6 49.6 84.5 | 60.7 40.9 36.9 53.5 48.4
accuracy AVG 51.5 54.9 50.6 55.5 56.6 57.7 54.9 57.1 93.0 | 60.7 50.9 42.3 58.2 56.3
miou     1   21.9 19.8 24.6 21.4 21.5 22.9 22.1 22.6 81.5 | 28.2 24.1 11.0 27.6 26.8
miou     2   23.0 19.8 23.8 21.2 21.4 20.4 19.8 19.9 77.1 | 28.2 21.3 10.6 27.5 26.7
miou     3   13.2 13.6 12.0 11.9 13.5 13.7 12.5 13.6 83.3 | 28.2 24.0  7.9 27.4 25.8
miou     4   33.7 49.5 30.1 42.7 45.7 48.3 45.6 47.6 90.9 | 28.2 30.9  9.3 26.2 26.3
miou     5   24.1 27.9 28.3 31.0 30.8 34.4 29.0 34.9 67.2 | 28.2 17.4  7.4 23.0 20.0
miou     AVG 23.2 26.1 23.8 25.6 26.6 27.9 25.8 27.7 80.0 | 28.2 23.5  9.2 26.3 25.1
"""


def published_values() -> pd.DataFrame:
    """The published cells as tidy rows: block, metric, method, row, seed (0), value (%)."""
    recs = []
    for line in PUBLISHED.strip().splitlines():
        head, gen = line.split("|")
        metric, row, *adapt = head.split()
        for block, methods, nums in (
            (ADAPTATION, ADAPTATION_METHODS, adapt),
            (GENERALIZATION, GENERALIZATION_METHODS, gen.split()),
        ):
            if len(nums) != len(methods):
                raise ValueError(f"paper table, {metric} {row} {block.name}: bad transcription")
            recs += [
                {"block": block.name, "metric": metric, "method": m, "row": row, "seed": 0,
                 "value": float(v)}
                for m, v in zip(methods, nums, strict=True)
            ]  # fmt: skip
    return pd.DataFrame(recs)


def paper_table() -> ResultTable:
    """The published table (its AVG row as published, not recomputed from rounded cells)."""
    return ResultTable(
        values=published_values(), scenes=list(SCENES), blocks=PAPER_BLOCKS,
        frames={s: (float(a), float(b)) for s, (a, b) in FRAMES.items()},
        display={"URMA": "URMA (oracle)"}, meta=META, title="Frey et al. 2022, Table tab:verify",
    )  # fmt: skip


def comparison_markdown(ours: ResultTable, paper: ResultTable | None = None) -> str:
    """Ours next to the paper's, cell by cell: "ours / paper (Δ)". Our scenes are matched to
    the paper's scenes 1-5 by position (configs/scannet.yaml lists scene0000-scene0004)."""
    paper = paper or paper_table()
    rows = list(zip(ours.scenes, paper.scenes, strict=False)) + [(AVG, AVG)]
    out = [
        "Ours / the paper's published value (difference, percentage points). Our scenes are "
        "matched to the paper's scenes 1-5 by position.\n"
    ]
    if len(ours.scenes) != len(paper.scenes):
        out.append(
            f"Note: this run has {len(ours.scenes)} scene(s), the paper {len(paper.scenes)}: "
            "the AVG rows average different scenes and are not comparable.\n"
        )
    for metric, label in METRICS.items():
        for block in PAPER_BLOCKS:
            methods = [m for m in paper.methods(block) if m in ours.methods(block)]
            if not methods:
                continue
            header = ["Scene (ours = paper)", *[paper.header(m) for m in methods]]
            body = []
            for our_row, paper_row in rows:
                cells = [our_row if our_row == paper_row else f"{our_row} = {paper_row}"]
                for m in methods:
                    a = ours.cell(metric, block, m, our_row)
                    b = paper.cell(metric, block, m, paper_row)
                    if a is None or b is None:
                        cells.append("–")
                        continue
                    cells.append(f"{format_cell(a)} / {b[0]:.1f} ({a[0] - b[0]:+.1f})")
                body.append(cells)
            out.append(
                f"### {block.name}, {label} (%)\n\n"
                + markdown_table(header, body, "l" + "r" * len(methods))
            )
    return "\n".join(out)
