"""The sequential protocol: the accuracy matrix R[t, i] (score on scene i after training step t)
and its backward transfer / forgetting (scenecl.benchmark.metrics.continual).

Input is the runner's ``sequential.csv`` (tidy; columns ``strategy, seed, kind, step,
trained_scene, eval_scene, accuracy, miou``; ``kind`` = ``matrix`` for the cells, ``bwt`` /
``forgetting`` for its per-seed summaries, which we recompute from the cells), or, when that file
is absent, the sequential rows of ``metrics.csv`` (stream ``test``, last round of each strategy).
Steps are 0-based; step t trains on ``trained_scene``. Scores are fractions, shown in percent.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from scenecl.benchmark.errors import UserError
from scenecl.benchmark.metrics.continual import backward_transfer, forgetting
from scenecl.benchmark.pipeline.measurement import PRED, PRETRAINED
from scenecl.benchmark.report.names import primary_selection
from scenecl.benchmark.report.tables import METRICS, check_metrics, markdown_table

MATRIX_COLUMNS = ("strategy", "seed", "step", "trained_scene", "eval_scene", "accuracy", "miou")


def matrix_rows(seq: pd.DataFrame, source: str = "sequential.csv") -> pd.DataFrame:
    """The matrix cells of a ``sequential.csv`` table, validated."""
    if "kind" in seq.columns:
        seq = seq[seq["kind"] == "matrix"]
    missing = [c for c in MATRIX_COLUMNS if c not in seq.columns]
    if missing:
        raise UserError(
            f"{source}: missing column(s) {', '.join(missing)}; expected "
            f"{', '.join(MATRIX_COLUMNS)} (and optionally kind). Regenerate it with `scenecl run`"
        )
    out = seq[list(MATRIX_COLUMNS)].copy()
    out["step"] = pd.to_numeric(out["step"], errors="coerce").astype(int)
    for c in ("strategy", "trained_scene", "eval_scene"):
        out[c] = out[c].astype(str)
    return out


def rows_from_metrics(df: pd.DataFrame) -> pd.DataFrame | None:
    """Matrix cells from the sequential rows of metrics.csv (None if there are none)."""
    need = {"protocol", "step", "eval_scene", "round", "strategy"}
    if not need <= set(df.columns):
        return None
    df = check_metrics(df)
    d = df[(df["protocol"] == "sequential") & (df["stream"] == "test")]
    d = d[(d["kind"] == PRED) & (d["strategy"] != PRETRAINED)]
    d = d[d["selection"] == d["strategy"].map(primary_selection)]
    if d.empty:
        return None
    last = d.groupby("strategy")["round"].transform("max")
    d = d[d["round"] == last]
    out = d.rename(columns={"scene": "trained_scene"})[list(MATRIX_COLUMNS)].copy()
    out["step"] = out["step"].astype(int)
    return out


def _scene_order(rows: pd.DataFrame) -> list[str]:
    trained = rows.sort_values("step").drop_duplicates("step")["trained_scene"].tolist()
    trained = list(dict.fromkeys(trained))
    return trained + sorted(set(rows["eval_scene"]) - set(trained))


def matrix(rows: pd.DataFrame, strategy: str, metric: str = "accuracy", seed=None) -> pd.DataFrame:
    """R in percent: index ``"t: scene"`` per step, columns eval scenes in training order; the
    mean over seeds unless ``seed`` is given."""
    r = rows[rows["strategy"] == strategy]
    if seed is not None:
        r = r[r["seed"] == seed]
    order = _scene_order(r)
    R = r.pivot_table(index="step", columns="eval_scene", values=metric, aggfunc="mean") * 100
    R = R.reindex(columns=order)
    names = r.drop_duplicates("step").set_index("step")["trained_scene"]
    R.index = [f"{t}: {names[t]}" for t in R.index]
    return R


def transfer_summary(rows: pd.DataFrame) -> pd.DataFrame:
    """Per strategy and metric: BWT, forgetting and the final average score (mean over scenes
    after the last step), each as mean and std over seeds, in percentage points."""
    recs = []
    for strategy in dict.fromkeys(rows["strategy"]):
        for metric in METRICS:
            per_seed = []
            for seed in sorted(set(rows.loc[rows["strategy"] == strategy, "seed"])):
                R = matrix(rows, strategy, metric, seed)
                T = len(R)
                square = R.iloc[:, :T].to_numpy(float)  # trained scenes, in step order
                per_seed.append(
                    (backward_transfer(square), forgetting(square), float(np.mean(square[-1])))
                )
            v = np.array(per_seed)
            std = v.std(axis=0, ddof=1) if len(v) > 1 else np.full(3, np.nan)
            recs.append({
                "strategy": strategy, "metric": metric, "seeds": len(v), "steps": T,
                "bwt": v[:, 0].mean(), "bwt_std": std[0], "forgetting": v[:, 1].mean(),
                "forgetting_std": std[1], "final_avg": v[:, 2].mean(), "final_avg_std": std[2],
            })  # fmt: skip
    return pd.DataFrame(recs)


def _pm(mean: float, std: float, fmt: str = "+.1f") -> str:
    if not np.isfinite(mean):
        return "–"
    return format(mean, fmt) + (f" ± {std:.1f}" if np.isfinite(std) else "")


def to_markdown(rows: pd.DataFrame) -> str:
    summary = transfer_summary(rows)
    out = [
        "Backward transfer BWT = mean over i < T of R[T, i] − R[i, i]; forgetting = mean over "
        "i < T of max_{l < T} R[l, i] − R[T, i] (Chaudhry et al. 2018); final = mean over scenes "
        "of R[T, ·]. Percentage points; mean ± std over seeds.\n",
        markdown_table(
            ["Strategy", "Metric", "Seeds", "Steps", "BWT", "Forgetting", "Final"],
            [
                [r.strategy, METRICS[r.metric], str(r.seeds), str(r.steps),
                 _pm(r.bwt, r.bwt_std), _pm(r.forgetting, r.forgetting_std),
                 _pm(r.final_avg, r.final_avg_std, ".1f")]
                for r in summary.itertuples()
            ],  # fmt: skip
            "llrrrrr",
        ),
    ]
    for strategy in dict.fromkeys(rows["strategy"]):
        R = matrix(rows, strategy, "accuracy")
        body = [[i, *(f"{v:.1f}" if np.isfinite(v) else "–" for v in R.loc[i])] for i in R.index]
        out.append(
            f"### {strategy}: accuracy (%) after each step\n\n"
            + markdown_table(["Step: trained", *R.columns], body, "l" + "r" * len(R.columns))
        )
    return "\n".join(out)
