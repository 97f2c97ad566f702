"""End to end on the smoke config: the grid, its metrics.csv, MLflow, resume and the CLI errors."""

import csv
import subprocess
import sys
import time

import pytest

from benchmark.cli import main
from benchmark.config import save_config
from benchmark.runner import Runner, plan
from benchmark.tracking import default_tracking_uri


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def run(cfg, name="smoke", force=False):
    uri = default_tracking_uri(cfg.runs_dir + "/" + name)
    return Runner(cfg, name, uri, force=force).run()


@pytest.fixture
def full_run(smoke_cfg):
    return smoke_cfg, run(smoke_cfg)


def test_run_produces_every_table_column(full_run):
    cfg, path = full_run
    rows = read_rows(path)
    methods = {r["method"] for r in rows}
    for m in ["1-Pred", "1-Pse", "GT-Pse", "2-FT", "3-FT", "2-Pred", "2-Pse", "3-Pred",
              "3-Pse", "URMA", "URMA (last)"]:  # fmt: skip
        assert m in methods, m
    for r in rows:
        assert 0.0 <= float(r["accuracy"]) <= 1.0 and 0.0 <= float(r["miou"]) <= 1.0
    streams = {(r["method"], r["stream"]) for r in rows}
    assert ("2-Pred", "pretrain_test") in streams and ("1-Pse", "adapt") in streams
    # GT-Pse is the mapping's correctness check: on the frames that built the map it
    # reproduces ground truth (test poses also see surfaces the adaptation frames never saw)
    gt = [float(r["accuracy"]) for r in rows if r["method"] == "GT-Pse" and r["stream"] == "adapt"]
    assert min(gt) > 0.8
    # cost columns are present and plausible for adaptation jobs
    for r in rows:
        network = "Pse" not in r["method"]
        if r["strategy"] in ("finetune", "replay", "urma") and r["stream"] == "test" and network:
            assert int(r["grad_steps"]) >= 1 and float(r["wall_s"]) > 0
            assert int(r["samples_seen"]) >= int(r["grad_steps"])
            assert float(r["peak_rss_mb"]) > 50
    replay = [r for r in rows if r["method"] == "2-Pred" and r["stream"] == "test"]
    ft = [r for r in rows if r["method"] == "2-FT" and r["stream"] == "test"]
    assert all(int(r["memory_bytes"]) > 0 for r in replay)
    assert all(int(r["memory_bytes"]) == 0 for r in ft)
    # replay adds exactly batch * 1/4 memory samples to every step
    b = cfg.adapt.batch_size
    for r in replay:
        assert int(r["samples_seen"]) == int(r["grad_steps"]) * (b + b // 4)
    # the run ends with its report next to metrics.csv
    for name in ("table.md", "table.tex", "table.csv", "stats.md", "cost.md", "bars_accuracy.png"):
        assert (path.parent / name).stat().st_size > 0, name
    assert list(path.parent.glob("qualitative_*.png")), "qualitative grid missing"


def test_mlflow_has_parent_and_nested_runs(full_run):
    from mlflow.tracking import MlflowClient

    cfg, _ = full_run
    client = MlflowClient(default_tracking_uri(cfg.runs_dir + "/smoke"))
    exp = client.get_experiment_by_name("scenecl")
    runs = client.search_runs([exp.experiment_id], max_results=1000)
    parents = [r for r in runs if r.data.tags.get("scenecl.kind") == "parent"]
    jobs = [r for r in runs if r.data.tags.get("scenecl.kind") == "job"]
    assert len(parents) == 1 and len(jobs) == len(plan(cfg))
    pid = parents[0].info.run_id
    assert all(r.data.tags["mlflow.parentRunId"] == pid for r in jobs)
    assert parents[0].data.params["adapt.epochs"] == str(cfg.adapt.epochs)
    replay = next(r for r in jobs if r.data.tags["strategy"] == "replay")
    for tag in ("strategy", "scene", "round", "seed", "protocol"):
        assert tag in replay.data.tags
    keys = set(replay.data.metrics)
    assert any(k.startswith("Loss_Epoch") for k in keys), keys
    assert "2-Pred/test/accuracy" in keys or "3-Pred/test/accuracy" in keys
    assert "cost/grad_steps" in keys
    artifacts = {a.path for a in client.list_artifacts(pid)}
    assert {"metrics.csv", "config.yaml", "figures_data", "report"} <= artifacts
    report = {a.path for a in client.list_artifacts(pid, "report")}
    assert "report/table.md" in report and "report/bars_accuracy.png" in report


def test_rerun_skips_finished_jobs_and_refuses_another_config(full_run, capsys):
    cfg, path = full_run
    before = path.read_text()
    t = time.perf_counter()
    run(cfg)
    assert time.perf_counter() - t < 20
    assert "finished earlier" in capsys.readouterr().out
    assert path.read_text() == before
    other = cfg.model_copy(deep=True)
    other.adapt.epochs = 3
    from benchmark.errors import UserError

    with pytest.raises(UserError, match="another config"):
        run(other)


def test_unreachable_tracking_server_fails_before_any_work(smoke_cfg, tmp_path, capsys):
    cfg_path = tmp_path / "cfg.yaml"
    save_config(smoke_cfg, cfg_path)
    t = time.perf_counter()
    rc = main(["run", "--config", str(cfg_path), "--tracking-uri", "http://127.0.0.1:9"])
    assert rc == 2 and time.perf_counter() - t < 15
    err = capsys.readouterr().err
    assert "cannot reach the MLflow tracking server at http://127.0.0.1:9" in err
    assert not (tmp_path / "runs").exists()


def test_killed_run_resumes_with_identical_metrics(smoke_cfg, tmp_path):
    """SIGKILL mid-run, rerun: same numbers as an uninterrupted run."""
    cfg = smoke_cfg.model_copy(deep=True)
    cfg.adapt.strategies = ["replay"]
    cfg.data.scenes = ["scene0000"]
    reference = read_rows(run(cfg, "reference"))

    cfg_path = tmp_path / "cfg.yaml"
    save_config(cfg, cfg_path)
    cmd = [sys.executable, "-m", "benchmark.cli", "run", "--config", str(cfg_path),
           "--run-name", "killed"]  # fmt: skip
    proc = subprocess.Popen(cmd)
    jobs = tmp_path / "runs" / "killed" / "jobs"
    deadline = time.time() + 240
    while time.time() < deadline and len(list(jobs.glob("*.json"))) < 2:
        time.sleep(0.2)
        assert proc.poll() is None, "the run ended before it could be killed"
    proc.kill()
    proc.wait()
    assert len(list(jobs.glob("*.json"))) < len(plan(cfg))
    assert subprocess.run(cmd).returncode == 0
    resumed = read_rows(tmp_path / "results" / "killed" / "metrics.csv")
    keys = ["method", "stream", "eval_scene", "accuracy", "miou", "grad_steps", "samples_seen"]
    assert [[r[k] for k in keys] for r in resumed] == [[r[k] for k in keys] for r in reference]


def test_rounds_for_an_unknown_strategy_is_a_config_error(smoke_cfg, tmp_path, capsys):
    cfg_path = tmp_path / "cfg.yaml"
    save_config(smoke_cfg, cfg_path)
    assert main(["run", "--config", str(cfg_path), "adapt.rounds={replya: 2}"]) == 2
    assert "adapt.rounds: unknown strategy 'replya'" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()
