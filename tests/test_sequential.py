"""The sequential protocol: scenes adapt one after another; the accuracy matrix, BWT, forgetting."""

import csv
import json

import numpy as np
import pytest

from scenecl.benchmark.metrics.continual import backward_transfer, forgetting
from scenecl.benchmark.pipeline.job import Job, dependency, plan
from scenecl.benchmark.runs.runner import Runner
from scenecl.benchmark.tracking.tracker import default_tracking_uri
from scenecl.strategies.registry import resolve_all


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


def test_sequential_plan_is_a_chain_per_strategy(smoke_cfg):
    cfg = smoke_cfg.model_copy(deep=True)
    cfg.protocol = "sequential"
    cfg.adapt.strategies = ["replay", "finetune"]
    cfg.adapt.rounds = {"replay": 2}
    specs = resolve_all(cfg)
    jobs = plan(cfg, specs)
    a, b = cfg.data.scenes
    # scene k starts from the last round of scene k-1; round r+1 from round r
    assert dependency(cfg, specs, Job("replay", a, 1, 0)) is None
    assert dependency(cfg, specs, Job("replay", a, 2, 0)) == Job("replay", a, 1, 0)
    assert dependency(cfg, specs, Job("replay", b, 1, 0)) == Job("replay", a, 2, 0)
    assert dependency(cfg, specs, Job("finetune", b, 1, 0)) == Job("finetune", a, 1, 0)
    assert dependency(cfg, specs, Job("pretrained", b, 0, 0)) is None
    for job in jobs:  # every job after the one it starts from
        dep = dependency(cfg, specs, job)
        assert dep is None or jobs.index(dep) < jobs.index(job)


def test_sequential_chain_and_accuracy_matrix(smoke_cfg):
    from scenecl.benchmark.models.checkpoint import model_from_checkpoint, weights_hash
    from scenecl.benchmark.report.names import display_name

    cfg = smoke_cfg.model_copy(deep=True)
    cfg.protocol = "sequential"
    cfg.adapt.strategies = ["replay"]
    cfg.adapt.rounds = 1
    cfg.adapt.replay.scene_memory_size = 4
    specs = resolve_all(cfg)
    jobs = [j for j in plan(cfg, specs) if j.strategy == "replay"]
    assert [j.scene for j in jobs] == cfg.data.scenes
    assert dependency(cfg, specs, jobs[0]) is None
    assert dependency(cfg, specs, jobs[1]) == jobs[0]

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

    def pred_rows(record):
        return [r for r in record["rows"] if r["kind"] == "pred" and r["stream"] == "test"]

    assert pred_rows(first) and pred_rows(second)
    assert int(pred_rows(second)[0]["memory_bytes"]) > int(pred_rows(first)[0]["memory_bytes"])

    # metrics.csv: what was measured, by strategy / round / kind / selection (no display names)
    rows = list(csv.DictReader(open(path)))
    assert {"job", "strategy", "round", "kind", "selection"} <= set(rows[0])
    assert "method" not in rows[0]
    n = len(cfg.data.scenes)
    adapted = [r for r in rows if r["strategy"] == "replay" and r["kind"] == "pred"]
    assert {(r["round"], r["selection"]) for r in adapted} == {("1", "last")}
    assert {r["job"] for r in adapted} == {j.id for j in jobs}
    # after every step, every scene's test frames are scored: a row of the accuracy matrix
    tests = [r for r in adapted if r["stream"] == "test"]
    assert sorted((int(r["step"]), r["eval_scene"]) for r in tests) == [
        (t, s) for t in range(n) for s in cfg.data.scenes]  # fmt: skip
    # the final network's pseudo-labels (2-Pse) carry its round, 1; the reference job's 1-Pse
    # round 0, and GT-Pse is its own label source
    pse = [r for r in rows if r["kind"] == "pse"]
    assert {(r["strategy"], r["round"]) for r in pse} == {
        ("replay", "1"), ("pretrained", "0"), ("ground_truth", "0")}  # fmt: skip
    assert {r["stream"] for r in pse} == {"test", "adapt"}
    names = {display_name(r["strategy"], int(r["round"]), r["kind"], r["selection"])
             for r in rows}  # fmt: skip
    assert names == {"1-Pred", "1-Pse", "GT-Pse", "2-Pred", "2-Pse"}

    seq = list(csv.DictReader(open(path.parent / "sequential.csv")))
    matrix = [r for r in seq if r["kind"] == "matrix"]
    assert len(matrix) == n * n
    R = np.zeros((n, n))
    for r in matrix:
        R[int(r["step"]), cfg.data.scenes.index(r["eval_scene"])] = float(r["accuracy"])
    # the matrix cells are the adapted networks' test rows of metrics.csv
    for r in tests:
        assert R[int(r["step"]), cfg.data.scenes.index(r["eval_scene"])] == pytest.approx(
            float(r["accuracy"]))  # fmt: skip
    bwt = next(r for r in seq if r["kind"] == "bwt")
    assert float(bwt["accuracy"]) == pytest.approx(backward_transfer(R))
    forget = next(r for r in seq if r["kind"] == "forgetting")
    assert float(forget["accuracy"]) == pytest.approx(forgetting(R))
