"""The view of a ``scenecl run`` in MLflow's UI: its networks and pseudo-labels side by side,
grouped as the paper's table compares them, in the training-runs view.

What MLflow 3.18's UI reads (its server's JavaScript bundle):

- The experiment's kind, which picks the GenAI view ("Send your first trace") or the training
  runs, is the page's ``workflowType`` query parameter (``genai`` or ``machine_learning``), else
  the browser's saved choice (localStorage ``mlflow.workflowType``, default ``genai``). It does
  not read the experiment's ``mlflow.experimentKind`` tag, so the link carries the parameter.
- A saved view is an experiment tag ``mlflow.sharedViewState.<id>``: JSON ``{name, createdAt,
  updatedAt, state}``, where ``state`` is a JSON string of the search (``searchFilter``,
  ``orderByKey``, ``orderByAsc``) and the runs table's state (``selectedColumns`` as
  ``metrics.`test/accuracy```, ``columnOrder``, ``columnWidths``, ``groupBy``).
  ``?viewStateShareKey=<id>`` opens it; the page's "Views" menu lists it.
- The table shows only the columns of ``selectedColumns`` (default: source, models, dataset);
  every other param, metric and tag is behind "Columns". A search that matches child runs shows
  them folded under their parent run; grouped (``groupBy``), they are rows of their groups.
"""

from __future__ import annotations

import json
import re
import time
from urllib.parse import quote

from scenecl.benchmark.tracking.tracker import RUN_NAME_TAG, Tracker, retried

VIEW_TAG = "mlflow.sharedViewState."
TRAINING_RUNS = "workflowType=machine_learning"
# the runs of one `scenecl run` that score something on the scenes' test frames: its networks
# and its labellings (not the parent run, not the pre-training)
COMPARE_FILTER = "tags.`{tag}` = '{run}' and metrics.`test/accuracy` >= 0"
# what tells the paper's columns apart (1-Pred, 2-FT, 2-Pse, GT-Pse, URMA (oracle)...)
GROUP_BY = ("strategy", "round", "kind", "selection")
# the table's columns, in order after the run's name: the paper's adaptation and generalization
# scores, then what each run scored
COLUMNS = ("metrics.`test/accuracy`", "metrics.`test/miou`", "metrics.`pretrain_test/accuracy`",
           "metrics.`pretrain_test/miou`", "tags.`scene`", "tags.`seed`", "tags.`strategy`",
           "tags.`round`", "tags.`kind`", "tags.`selection`")
RUN_NAME = "attributes.`Run Name`"  # the column that names a group: wide enough to read it


def compare_filter(run_name: str) -> str:
    """The search that shows a run's networks and pseudo-labels (the README's filter)."""
    return COMPARE_FILTER.format(tag=RUN_NAME_TAG, run=run_name)


def view_id(run_name: str) -> str:
    return "scenecl-" + re.sub(r"[^A-Za-z0-9_.-]", "_", run_name)


def compare_view(run_name: str) -> str:
    """The saved view's tag value: the run's test scores, averaged over scenes and seeds per
    strategy, round, kind and checkpoint selection (one row per column of the paper's table,
    each opening to its scenes)."""
    state = {
        "searchFilter": compare_filter(run_name),
        "orderByKey": "metrics.`test/accuracy`", "orderByAsc": False,
        "selectedColumns": list(COLUMNS),
        "columnOrder": [RUN_NAME, *COLUMNS], "columnWidths": {RUN_NAME: 440},
        "groupBy": {"aggregateFunction": "average",
                    "groupByKeys": [{"mode": "tag", "groupByData": k} for k in GROUP_BY]},
    }  # fmt: skip
    now = int(time.time() * 1000)
    return json.dumps({"name": f"{run_name}: the paper's comparison", "createdAt": now,
                       "updatedAt": now, "state": json.dumps(state)})


def save_compare_view(tracker: Tracker) -> str:
    """Save the run's view on its experiment (again on a rerun); returns its id."""
    vid = view_id(tracker.run_name)
    retried(tracker.uri, "save the run's view", tracker.client.set_experiment_tag,
            tracker.experiment_id, VIEW_TAG + vid, compare_view(tracker.run_name))
    return vid


def view_url(server: str, experiment_id: str, vid: str) -> str:
    """The page of the saved view ``vid`` on an MLflow ``server`` (http://host:port)."""
    return (f"{server.rstrip('/')}/#/experiments/{experiment_id}/runs?{TRAINING_RUNS}"
            f"&viewStateShareKey={quote(vid)}")
