"""The line a run ends with: per block, the best network that competes (no oracle, no
pseudo-labels, not the block's reference) by mean accuracy over the scenes, with a 95%
t-interval of that mean over scenes (seeds averaged within a scene first: the scene is the
unit). An online run's line is of prequential accuracy, the accuracy while it adapted."""

from __future__ import annotations

import numpy as np

from scenecl.benchmark.pipeline.measurement import PREQUENTIAL
from scenecl.benchmark.report.stats import LEVEL, scene_means, t_interval
from scenecl.benchmark.report.tables import ADAPTATION, GENERALIZATION, Block, ResultTable

METRIC = "accuracy"


def _competitors(table: ResultTable, block: Block) -> list[str]:
    oracle_selection = {m for m, shown in table.display.items() if shown.endswith("(oracle)")}
    return [m for m in table.methods(block)
            if not table.is_pse(m) and m not in table.oracles and m not in oracle_selection
            and m not in block.bold_excludes]


def best(table: ResultTable, block: Block) -> tuple[str, float, float, float, int] | None:
    """(method, mean, lo, hi, scenes) of the best competing network of ``block``, or None."""
    found = None
    for m in _competitors(table, block):
        per_scene = scene_means(table.values, m, block, METRIC)
        if per_scene.empty:
            continue
        mean = float(per_scene.mean())
        lo, hi = t_interval(per_scene.to_numpy())
        if found is None or mean > found[1]:
            found = (m, mean, lo, hi, per_scene.size)
    return found


def _phrase(table: ResultTable, found: tuple[str, float, float, float, int]) -> str:
    """``2-Pred 58.2% (95% CI 49.1–67.3 over 5 scenes)``."""
    m, mean, lo, hi, n = found
    ci = f"{LEVEL:.0%} CI {lo:.1f}–{hi:.1f} over " if np.isfinite(lo) else ""
    return f"{table.header(m)} {mean:.1f}% ({ci}{n} scene{'s' if n != 1 else ''})"


def headline(table: ResultTable) -> str | None:
    """``best non-oracle network on Adaptation accuracy 2-Pred 58.2% (95% CI 49.1–67.3 over 5
    scenes); on Generalization accuracy …``; of an online run's table (a block of stream
    prequential) ``best non-oracle strategy on prequential accuracy Replay 51.0% (…)``; None
    when no block has a competing network."""
    online = next((b for b in table.blocks if b.stream == PREQUENTIAL), None)
    if online is not None:
        found = best(table, online)
        return None if found is None else (
            f"best non-oracle strategy on {PREQUENTIAL} {METRIC} {_phrase(table, found)}")
    parts = []
    for block in (ADAPTATION, GENERALIZATION):
        if (b := best(table, block)) is None:
            continue
        parts.append(f"{block.name} {METRIC} {_phrase(table, b)}")
    return "best non-oracle network on " + "; on ".join(parts) if parts else None
