"""The paper's column names, made from what a measurement is (strategy, round, kind, selection).

``1-Pred`` / ``1-Pse``: the pre-trained network and the pseudo-labels fused from it; ``k-Pred``
/ ``k-Pse``: the paper's method (the primary strategy, replay) after k−1 rounds; other strategies
``k-<label>`` (2-FT, 2-LwF) with pseudo-labels ``k-Pse (<name>)``; strategies without map rounds
by their label alone (URMA); a checkpoint selection other than the strategy's first gets a suffix
(``URMA (last)``); ``GT-Pse``: ground truth fused and rendered back (the upper bound); a
strategy that trains on ground truth (an oracle spec) is marked: ``GT-FT (oracle)``.

An online run (``protocol: online``) has no rounds: a strategy is named by its label alone
(Frozen, TENT, FT), the primary strategy, whose label names the paper's rounds (2-Pred), by its
strategy (Replay); the reference keeps its names (1-Pred, 1-Pse, GT-Pse).

This module, the report's, is the only place that makes these names.
"""

from __future__ import annotations

from collections.abc import Callable

import pandas as pd

from scenecl.benchmark.errors import UserError
from scenecl.benchmark.pipeline.measurement import GROUND_TRUTH, PRED, PRETRAINED, PSE
from scenecl.strategies.registry import BUILTIN, resolve
from scenecl.strategies.spec import AVALANCHE_PREFIX, StrategySpec

UPPER_BOUND = "GT-Pse"
ORACLE = " (oracle)"  # suffix of an oracle strategy's networks: an upper bound, not a method


def _spec(strategy: str) -> StrategySpec:
    """The strategy's spec, without importing Avalanche; a strategy whose code is not
    importable here (a metrics.csv from elsewhere) is named by its name."""
    if strategy in BUILTIN:
        return BUILTIN[strategy]
    short = strategy.split(":", 1)[-1]
    if not strategy.startswith(AVALANCHE_PREFIX):
        try:
            return resolve(strategy)
        except UserError:
            short = short.removeprefix("make_")  # as resolve labels a factory
    return StrategySpec(strategy, "", label=short)


def display_name(strategy: str, round: int, kind: str, selection: str = "last") -> str:
    """The table column of a measurement (see the module docstring)."""
    if strategy == GROUND_TRUTH:
        return UPPER_BOUND
    if strategy == PRETRAINED or round == 0:
        return "1-Pse" if kind == PSE else "1-Pred"
    spec = _spec(strategy)
    if kind == PSE:
        suffix = "" if spec.primary else f" ({strategy.split(':')[-1]})"
        return f"{round + 1}-Pse{suffix}"
    name = f"{round + 1}-{spec.label}" if spec.map_rounds else spec.label
    name += ORACLE if spec.oracle else ""
    return name if selection == spec.selections[0] else f"{name} ({selection})"


def online_name(strategy: str, round: int, kind: str, selection: str = "last") -> str:
    """The online report's row of a measurement (see the module docstring)."""
    if strategy in (PRETRAINED, GROUND_TRUTH) or round == 0 or kind == PSE:
        return display_name(strategy, round, kind, selection)
    spec = _spec(strategy)
    name = spec.name.capitalize() if spec.primary else spec.label
    name += ORACLE if spec.oracle else ""
    return name if selection == spec.selections[0] else f"{name} ({selection})"


Namer = Callable[[str, int, str, str], str]  # display_name or online_name


def is_oracle(strategy: str) -> bool:
    """The strategy sees ground truth of the scene (its spec's ``oracle``)."""
    return strategy not in (PRETRAINED, GROUND_TRUTH) and _spec(strategy).oracle


def adapts(strategy: str) -> bool:
    """The strategy changes the network (``frozen`` and the reference jobs do not)."""
    return strategy not in (PRETRAINED, GROUND_TRUTH) and _spec(strategy).adapts


def oracle_labels(strategy: str) -> str:
    """What an oracle strategy trains on, in words for a table's note."""
    if _spec(strategy).targets == "gt_pseudo":
        return "GT-Pse (the scene's ground truth fused in its map)"
    return "the scene's ground truth"


def primary_selection(strategy: str) -> str:
    """The checkpoint selection a strategy saves and is compared by (its spec's first)."""
    return _spec(strategy).selections[0]


def with_display_names(df: pd.DataFrame, name: Namer = display_name) -> pd.DataFrame:
    """``df`` with a ``method`` column of display names (rows need strategy, round, kind and
    selection); ``name``: :func:`display_name`, or :func:`online_name` for an online run."""
    names = {key: name(*key) for key in
             df[["strategy", "round", "kind", "selection"]].drop_duplicates().itertuples(
                 index=False, name=None)}  # fmt: skip
    keys = zip(df["strategy"], df["round"], df["kind"], df["selection"], strict=True)
    return df.assign(method=[names[k] for k in keys])


def from_legacy(df: pd.DataFrame) -> pd.DataFrame:
    """A metrics.csv written before measurements had a ``kind`` column (scenecl < 0.2, which
    wrote display names in ``method`` and the job's round in ``round``): the kind, the GT-Pse
    label source and the labelling network's round (``k-Pse``: k − 1), from ``method``."""
    if "kind" in df.columns or "method" not in df.columns:
        return df
    if "job" not in df.columns and {"strategy", "scene", "round", "seed"} <= set(df.columns):
        df = df.assign(job=[f"{st.replace(':', '-')}__{sc}__r{r}__s{se}" for st, sc, r, se in
                            zip(df["strategy"], df["scene"], df["round"], df["seed"],
                                strict=True)])  # fmt: skip
    method = df["method"].astype(str)
    pse = method.str.match(rf"(\d+-Pse|{UPPER_BOUND}$)")  # not GT-Pse-FT: a network
    k = pd.to_numeric(method.str.extract(r"^(\d+)-Pse", expand=False), errors="coerce")
    return df.assign(kind=[PSE if p else PRED for p in pse],
                     strategy=df["strategy"].where(method != UPPER_BOUND, GROUND_TRUTH),
                     round=(k - 1).fillna(df["round"]).astype(int))
