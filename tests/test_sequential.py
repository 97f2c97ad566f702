"""The sequential protocol: scenes adapt one after another; the accuracy matrix, BWT, forgetting."""

import csv
import json

import numpy as np
import pytest

from benchmark.continual_metrics import backward_transfer, forgetting
from benchmark.runner import Runner, plan, previous
from benchmark.tracking import default_tracking_uri


def test_bwt_and_forgetting_by_hand():
    # rows: after training step t; columns: evaluated scene
    R = np.array([[0.60, 0.30, 0.20],
                  [0.50, 0.70, 0.25],
                  [0.40, 0.65, 0.80]])  # fmt: skip
    # BWT = mean(R[2,0]-R[0,0], R[2,1]-R[1,1]) = mean(-0.20, -0.05)
    assert backward_transfer(R) == pytest.approx(-0.125)
    # forgetting = mean(max(0.60, 0.50)-0.40, max(0.70)-0.65) = mean(0.20, 0.05)
    assert forgetting(R) == pytest.approx(0.125)
    assert np.isnan(backward_transfer(R[:1, :1]))


def test_sequential_chain_and_accuracy_matrix(smoke_cfg):
    from benchmark.checkpoint import model_from_checkpoint
    from benchmark.scenario import weights_hash

    cfg = smoke_cfg.model_copy(deep=True)
    cfg.protocol = "sequential"
    cfg.adapt.strategies = ["replay"]
    cfg.adapt.rounds = 1
    cfg.adapt.replay.scene_memory_size = 4
    jobs = [j for j in plan(cfg) if j.strategy == "replay"]
    assert [j.scene for j in jobs] == cfg.data.scenes
    assert previous(cfg, jobs[0]) is None and previous(cfg, jobs[1]) == jobs[0]

    runner = Runner(cfg, "seq", default_tracking_uri(f"{cfg.runs_dir}/seq"))
    path = runner.run()
    # scene k is pseudo-labelled by the network adapted through scene k-1
    first, second = (json.loads((runner.run_dir / "jobs" / f"{j.id}.json").read_text())
                     for j in jobs)  # fmt: skip
    after_first, _ = model_from_checkpoint(runner.ckpt_path(jobs[0]), "cpu")
    assert second["pseudo_labels_from"] == weights_hash(after_first)
    assert first["pseudo_labels_from"] != second["pseudo_labels_from"]
    # the second scene replays pseudo-labelled samples of the first one
    assert (runner.run_dir / "memory" / f"{jobs[0].id}.npz").is_file()
    mem = [r for r in second["rows"] if r["stream"] == "test"]
    assert int(mem[0]["memory_bytes"]) > int(first["rows"][0]["memory_bytes"])

    rows = list(csv.DictReader(open(path.parent / "sequential.csv")))
    matrix = [r for r in rows if r["kind"] == "matrix"]
    n = len(cfg.data.scenes)
    assert len(matrix) == n * n
    R = np.zeros((n, n))
    for r in matrix:
        R[int(r["step"]), cfg.data.scenes.index(r["eval_scene"])] = float(r["accuracy"])
    bwt = next(r for r in rows if r["kind"] == "bwt")
    assert float(bwt["accuracy"]) == pytest.approx(backward_transfer(R))
