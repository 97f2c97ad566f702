"""What a job measures: one :class:`Measurement` per (network or label source, stream, scene).

A measurement names what was scored by four fields, never by a display name:

- ``strategy``: the adaptation strategy (``adapt.strategies``), :data:`PRETRAINED` for the
  un-adapted network, or :data:`GROUND_TRUTH` for labels fused from ground truth (GT-Pse);
- ``round``: map-labelling rounds the network went through (0 = pre-trained). For pseudo-labels,
  the round of the network whose predictions were fused (1-Pse is round 0);
- ``kind``: ``pred`` (a network's predictions) or ``pse`` (pseudo-labels rendered from a map);
- ``selection``: which checkpoint of training (``last``, ``oracle-best-epoch``).

A labelling (the pseudo-labels of one label source) gives ``pse`` rows on streams ``test`` and
``adapt`` and, for a network, a ``pred`` row on stream ``adapt``: the labelling network's own
scores on the frames it labelled, with the same strategy and round as its ``pse`` rows.

The paper's column names (2-Pred, URMA (last)) are made from these in the report
(:mod:`scenecl.benchmark.report.names`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

PRETRAINED = "pretrained"
GROUND_TRUTH = "ground_truth"
PRED, PSE = "pred", "pse"
LABELLED = "adapt"  # the stream of the frames a labelling labels (the adaptation frames)
ONLINE, PREQUENTIAL = "online", "prequential"  # the online protocol's: per chunk, whole stream

# The pseudo-label diagnostics (shares in [0, 1], of a labelling's pse rows; empty where they do
# not apply; see labelling.PseudoLabels.diagnostics), the scores metrics.csv keeps, and those
# logged to MLflow
DIAGNOSTICS = ("corrected", "broken", "majority_share", "multi_view_share", "mapped_share",
               "mapped_accuracy")
SCORES = ("accuracy", "miou", "mean_class_accuracy", "coverage", "pixels", *DIAGNOSTICS)
TRACKED = ("accuracy", "miou", *DIAGNOSTICS)

# metrics.csv columns, in order: what the run measured, the same on every rerun of its config
COLUMNS = [
    "run", "protocol", "job", "seed", "strategy", "scene", "round", "kind", "selection", "step",
    "stream", "eval_scene", "accuracy", "miou", "mean_class_accuracy", "coverage", "pixels",
    "train_frames", "test_frames", "grad_steps", "samples_seen", "memory_bytes", *DIAGNOSTICS,
]  # fmt: skip
# A job's cost that depends on the machine, not on the method: timings.csv, one row per job, so
# that metrics.csv regenerates byte for byte
TIMINGS = ("wall_s", "peak_rss_mb")
# the online protocol's too: per frame, the ms to predict, to fuse in the map and to adapt
ONLINE_TIMINGS = ("predict_ms", "integrate_ms", "adapt_ms")
TIMING_COLUMNS = ["job", *TIMINGS]
ONLINE_TIMING_COLUMNS = [*TIMING_COLUMNS, *ONLINE_TIMINGS]
TIMINGS_FILE = "timings.csv"


@dataclass(frozen=True)
class Measurement:
    """Scores of one network (or label source) on one stream of one scene.

    ``stream``: ``test`` (the scene's held-out frames), ``adapt`` (its adaptation frames: only
    labellings) or ``pretrain_test`` (the pre-training test split: generalization).
    ``step``: position in the sequential protocol (0 otherwise). ``scores``: accuracy, miou,
    mean_class_accuracy, coverage, pixels (and, of a labelling, :data:`DIAGNOSTICS`).
    ``cost``: frames, time, steps, memory of the job."""

    strategy: str
    round: int
    kind: str
    selection: str
    stream: str
    eval_scene: str
    scores: dict
    cost: dict = field(default_factory=dict)
    step: int = 0

    def row(self, **context: object) -> dict:
        """The metrics.csv row; ``context``: run, protocol, job (its id), seed, scene."""
        d = asdict(self)
        scores, cost = d.pop("scores"), d.pop("cost")
        return {**context, **d, **{k: scores[k] for k in SCORES if k in scores}, **cost}

    @classmethod
    def from_row(cls, row: dict) -> Measurement:
        scores = {k: row[k] for k in SCORES if k in row}
        fields = {"strategy", "round", "kind", "selection", "stream", "eval_scene", "step"}
        cost = {k: v for k, v in row.items()
                if (k in COLUMNS or k in TIMINGS or k in ONLINE_TIMINGS)
                and k not in fields and k not in scores
                and k not in ("run", "protocol", "job", "seed", "scene")}
        return cls(**{k: row[k] for k in fields}, scores=scores, cost=cost)

    @property
    def metrics(self) -> dict[str, float]:
        """MLflow metrics of the :data:`TRACKED` scores it has (a diagnostic that does not apply
        is None: not logged), under the score's name: what was scored (a network, pseudo-labels,
        GT-Pse) is in the tags of the run it is logged to, so ``test/accuracy`` is one column."""
        return {k: self.scores[k] for k in TRACKED if self.scores.get(k) is not None}

    @property
    def is_labelling(self) -> bool:
        """Measures a labelling (pseudo-labels, or the labelling network on the frames it
        labelled), not a network's evaluation."""
        return self.kind == PSE or self.stream == LABELLED

    @property
    def tracking_step(self) -> int:
        """MLflow step: a labelling's round (a job labels twice in its last round), else the
        step in the sequential protocol."""
        return self.round if self.is_labelling else self.step
