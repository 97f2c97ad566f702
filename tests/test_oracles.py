"""The supervised upper bounds: GT-FT trains on the adaptation frames' ground truth, GT-Pse-FT on
the pseudo-labels fused from it; one round each from the pre-trained network, no pseudo-label
rows of their own, marked as oracles in the report and kept out of its comparisons."""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pandas as pd
import pytest
import strategy_data as tiny
import torch

from scenecl.benchmark.config import load_config
from scenecl.benchmark.data.frames import SceneFrames
from scenecl.benchmark.errors import ConfigError
from scenecl.benchmark.pipeline import experience
from scenecl.benchmark.pipeline import job as jobs
from scenecl.benchmark.pipeline.measurement import GROUND_TRUTH, PRED, PRETRAINED, PSE
from scenecl.benchmark.report import stats
from scenecl.benchmark.report.names import display_name, from_legacy
from scenecl.benchmark.report.tables import build_table, to_markdown
from scenecl.strategies import LAST, StrategySpec
from scenecl.strategies.registry import BUILTIN, resolve_all

ALL = "adapt.strategies=[finetune, replay, urma, supervised, supervised_gt_pse]"
ORACLES = ("supervised", "supervised_gt_pse")


def test_names_mark_the_oracles():
    assert display_name("supervised", 1, PRED, LAST) == "GT-FT (oracle)"
    assert display_name("supervised_gt_pse", 1, PRED, LAST) == "GT-Pse-FT (oracle)"
    assert display_name("finetune", 1, PRED, LAST) == "2-FT"


def test_fixed_targets_need_an_oracle_without_map_rounds():
    for bad in ({}, {"map_rounds": False}, {"oracle": True}):  # each misses one condition
        with pytest.raises(ValueError, match="ground truth"):
            StrategySpec("x", "a.b:c", label="X", targets="ground_truth", **bad)
    with pytest.raises(ValueError, match="targets"):
        StrategySpec("x", "a.b:c", label="X", targets="labels")


def test_the_plan_runs_each_oracle_once_from_the_pretrained_network():
    cfg = load_config("configs/smoke.yaml", [ALL])  # rounds: 2 for every map-labelled strategy
    specs = resolve_all(cfg)
    planned = jobs.plan(cfg, specs)
    for name in ORACLES:
        mine = [j for j in planned if j.strategy == name]
        assert [(j.scene, j.round) for j in mine] == [(s, 1) for s in cfg.data.scenes]
        assert all(jobs.dependency(cfg, specs, j) is None for j in mine)
    assert {j.round for j in planned if j.strategy == "finetune"} == {1, 2}


def test_rounds_for_an_oracle_are_refused():
    cfg = load_config("configs/smoke.yaml", [ALL, "adapt.rounds={supervised: 2}"])
    with pytest.raises(ConfigError, match="supervised has no map-labelling rounds"):
        resolve_all(cfg)


@pytest.fixture
def tiny_job(monkeypatch, tmp_path):
    """adapt_scene on a tiny network and tiny frames; label_with fused from ground truth
    (model None) gives labels of 2, from a network labels of 3; what reached the experience."""
    arrays = replace(tiny.scene_frames().adapt, refs=list(range(8)))  # len() counts refs
    frames = SceneFrames("tiny0", adapt=arrays, test=arrays)
    seen = {"labelled_by": []}

    def label_with(cfg, f, model, device):
        seen["labelled_by"].append(model)
        fill = 2 if model is None else 3
        return SimpleNamespace(adapt=np.full_like(f.adapt.labels, fill), source=str(fill))

    real = experience.scene_experience

    def scene_experience(images, labels, scene, **kw):
        seen["targets"] = labels
        return real(images, labels, scene, **kw)

    monkeypatch.setattr(jobs, "scene_experience", scene_experience)
    monkeypatch.setattr(jobs, "label_with", label_with)
    monkeypatch.setattr(jobs, "_load", lambda cfg, path, device: tiny.model())
    cfg = tiny.tiny_config(rounds=2)
    cfg.data.scenes = [frames.scene]
    store = SimpleNamespace(scene=lambda s: frames, pretrain=lambda split: frames.adapt)
    env = jobs.JobEnv(device=torch.device("cpu"), frames=store)

    def run(strategy: str):
        job = jobs.Job(strategy, frames.scene, 1, 0)
        out = jobs.JobOutputs(tmp_path / f"{strategy}.pt", tmp_path / f"{strategy}.npz")
        result = jobs.adapt_scene(cfg, job, jobs.JobInputs(tmp_path, tmp_path), out, env)
        return result, seen

    return run, frames


def test_the_supervised_job_trains_on_ground_truth(tiny_job):
    run, frames = tiny_job
    result, seen = run("supervised")
    assert seen["labelled_by"] == []  # no map: the frames' own ground truth
    np.testing.assert_array_equal(seen["targets"], frames.adapt.labels)
    assert result.labelled_by is None
    assert {m.kind for m in result.measurements} == {PRED}  # no pseudo-label rows


@pytest.mark.parametrize("strategy, fill, by_network", [
    ("supervised_gt_pse", 2, False),  # GT-Pse: fused from ground truth
    ("finetune", 3, True),  # the starting network's pseudo-labels
])  # fmt: skip
def test_the_spec_picks_the_pseudo_labels(tiny_job, strategy, fill, by_network):
    run, _ = tiny_job
    result, seen = run(strategy)
    assert (seen["targets"] == fill).all()
    assert [m is not None for m in seen["labelled_by"]] == [by_network]  # labelled once
    assert {m.kind for m in result.measurements} == {PRED}  # round 1 of 2: no final labels


def _metrics(values: dict[tuple[str, int, str, str], float]) -> pd.DataFrame:
    rows = []
    for (strategy, round, kind, selection), v in values.items():
        for scene in ("s0", "s1"):
            for stream in ("test", "pretrain_test"):
                rows.append({"seed": 0, "scene": scene, "strategy": strategy, "round": round,
                             "kind": kind, "selection": selection, "stream": stream,
                             "accuracy": v, "miou": v / 2})  # fmt: skip
    return pd.DataFrame(rows)


def test_the_report_sets_the_oracles_apart():
    df = _metrics({(PRETRAINED, 0, PRED, LAST): 0.5, (PRETRAINED, 0, PSE, LAST): 0.55,
                   (GROUND_TRUTH, 0, PSE, LAST): 0.95, ("replay", 1, PRED, LAST): 0.6,
                   ("finetune", 1, PRED, LAST): 0.58, ("supervised", 1, PRED, LAST): 0.9,
                   ("supervised_gt_pse", 1, PRED, LAST): 0.8})  # fmt: skip
    table = build_table(df)
    assert table.methods(table.blocks[0])[-3:] == ["GT-FT (oracle)", "GT-Pse-FT (oracle)",
                                                   "GT-Pse"]
    mark = table.cell("accuracy", table.blocks[0], "2-Pred", "s0")[2]
    assert mark == "bold"  # the oracles score higher but do not compete
    assert table.cell("accuracy", table.blocks[0], "GT-FT (oracle)", "s0")[2] == ""
    assert "| GT-FT (oracle) |" in to_markdown(table)
    # each note says what its oracle trained on
    assert [n.split(",")[0] for n in table.notes if "upper bound" in n] == [
        "GT-FT (oracle): trained on the scene's ground truth",
        "GT-Pse-FT (oracle): trained on GT-Pse (the scene's ground truth fused in its map)"]
    compared = {x for a, b, _ in stats.default_comparisons(table) for x in (a, b)}
    assert "2-FT" in compared and not compared & table.oracles


def test_legacy_names_of_networks_with_pse_in_them_are_networks():
    df = pd.DataFrame({"method": ["1-Pse", "2-Pse (finetune)", "GT-Pse", "2-FT",
                                  "GT-Pse-FT (oracle)"], "round": [1, 1, 0, 1, 1],
                       "strategy": ["pretrained", "finetune", "pretrained", "finetune",
                                    "supervised_gt_pse"]})  # fmt: skip
    assert from_legacy(df)["kind"].tolist() == [PSE, PSE, PSE, PRED, PRED]


def test_builtins_register_both_oracles():
    assert {n: (BUILTIN[n].targets, BUILTIN[n].oracle, BUILTIN[n].map_rounds) for n in ORACLES} \
        == {"supervised": ("ground_truth", True, False),
            "supervised_gt_pse": ("gt_pseudo", True, False)}  # fmt: skip
