"""End to end on the smoke config: the grid, its metrics.csv, MLflow, resume and the CLI errors."""

import csv
import time
from pathlib import Path

import forked
import psutil
import pytest
from in_process import scenecl
from servers import killed_on_exit

from scenecl.benchmark.cli import main
from scenecl.benchmark.config import save_config
from scenecl.benchmark.pipeline.job import plan
from scenecl.benchmark.report.names import display_name
from scenecl.benchmark.runs.runner import Runner
from scenecl.benchmark.tracking.tracker import default_tracking_uri
from scenecl.strategies.registry import resolve_all


def read_rows(path):
    with open(path) as f:
        rows = list(csv.DictReader(f))
    for r in rows:  # the report's column name of each measurement
        r["method"] = display_name(r["strategy"], int(r["round"]), r["kind"], r["selection"])
    return rows


def run(cfg, name="smoke", force=False):
    return Runner(cfg, name, default_tracking_uri(cfg.runs_dir), force=force).run()


def mlflow_runs(cfg):
    from mlflow.tracking import MlflowClient

    client = MlflowClient(default_tracking_uri(cfg.runs_dir))
    exp = client.get_experiment_by_name("scenecl")
    return client, exp, client.search_runs([exp.experiment_id], max_results=1000)


@pytest.fixture
def full_run(smoke_grid):
    return smoke_grid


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
        # (a pred row on stream adapt scores the labelling network, which this job did not train)
        if r["strategy"] in cfg.adapt.strategies and r["kind"] == "pred" and r["stream"] != "adapt":
            assert int(r["grad_steps"]) >= 1
            assert int(r["samples_seen"]) >= int(r["grad_steps"])
    # what varies by machine is in timings.csv, one row per job, so that metrics.csv can
    # regenerate byte for byte: a job's peak resident memory holds torch and the network, and
    # fits in the machine
    assert not {"wall_s", "peak_rss_mb"} & set(rows[0])
    with open(path.with_name("timings.csv")) as f:
        timings = list(csv.DictReader(f))
    assert sorted(t["job"] for t in timings) == sorted({r["job"] for r in rows})
    total_mb = psutil.virtual_memory().total / 2**20
    for t in timings:
        assert float(t["wall_s"]) > 0 and 100 < float(t["peak_rss_mb"]) < total_mb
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
    assert list(path.parent.glob("consistency_*.png")), "consistency figure missing"


def test_every_strategy_changes_the_network(full_run):
    """The smoke preset learns: every adapted network scores differently from the pre-trained
    one on some scene, so a strategy that never stepped its optimizer would be caught."""
    cfg, path = full_run
    rows = [r for r in read_rows(path) if r["stream"] == "test" and r["kind"] == "pred"]
    ref = {r["scene"]: float(r["accuracy"]) for r in rows if r["method"] == "1-Pred"}
    for method in {r["method"] for r in rows} - {"1-Pred"}:
        accs = {r["scene"]: float(r["accuracy"]) for r in rows if r["method"] == method}
        assert any(abs(accs[s] - ref[s]) > 1e-4 for s in accs), method


def test_mlflow_runs_compare_under_the_same_keys(full_run):
    cfg, path = full_run
    client, exp, runs = mlflow_runs(cfg)
    assert exp.tags.get("mlflow.experimentKind") == "custom_model_development"
    parents = [r for r in runs if r.data.tags.get("scenecl.kind") == "parent"]
    jobs = [r for r in runs if r.data.tags.get("scenecl.kind") == "job"]
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    parent = parents[0]
    networks = [r for r in jobs if r.data.tags["kind"] == "pred"]
    # one run per job, plus one per extra checkpoint selection (URMA's last epoch)
    specs = resolve_all(cfg)
    extra = sum(len(specs[j.strategy].selections) - 1 for j in plan(cfg, specs)
                if j.strategy in specs)
    assert len(networks) == len(plan(cfg, specs)) + extra
    assert all(r.info.status == "FINISHED" for r in jobs)
    # the run links to the MLflow run of its pre-training (the project's store; here the
    # session's tests share one cached pre-training, logged where it was first made: by a run,
    # or by no one when a test's script call made it first, and then there is no link)
    from scenecl.benchmark.models.checkpoint import load_checkpoint
    from scenecl.benchmark.pipeline.pretraining import ensure_pretrained

    logged = load_checkpoint(ensure_pretrained(cfg))["extra"]["mlflow_run_id"]
    assert parent.data.tags.get("scenecl.pretrain_run_id") == logged
    assert parent.data.tags["mlflow.source.git.commit"]
    for r in jobs:  # all children of the run's parent: a search lists them flat
        assert r.data.tags["mlflow.parentRunId"] == parent.info.run_id
        for tag in ("strategy", "scene", "round", "seed", "kind", "selection", "protocol"):
            assert tag in r.data.tags, (tag, r.info.run_name)
        # every network and every labelling, whatever its strategy, under the same keys
        assert {"test/accuracy", "test/miou"} <= set(r.data.metrics), r.info.run_name
    assert all("pretrain_test/accuracy" in r.data.metrics for r in networks)
    replay = next(r for r in networks if r.data.tags["strategy"] == "replay"
                  and r.data.tags["round"] == "2")
    keys = set(replay.data.metrics)
    assert any(k.startswith("Loss_Epoch") for k in keys), keys
    assert {"adapt/accuracy", "cost/grad_steps"} <= keys
    all_keys = set().union(*(r.data.metrics for r in jobs))
    assert not any("Pred" in k or "FT" in k or "URMA" in k or "pseudo_label" in k
                   for k in all_keys), all_keys
    artifacts = {a.path for a in client.list_artifacts(parent.info.run_id)}
    assert {"metrics.csv", "config.yaml", "figures_data", "report"} <= artifacts
    report = {a.path for a in client.list_artifacts(parent.info.run_id, "report")}
    assert "report/table.md" in report and "report/bars_accuracy.png" in report


def test_mlflow_pseudo_labels_are_runs_of_kind_pse(full_run):
    """Each labelling (1-Pse, GT-Pse, k-Pse) is a run of its own, tagged kind=pse with the
    strategy and round of metrics.csv, its scores under the networks' keys: one filter shows
    1-Pse and GT-Pse."""
    cfg, path = full_run
    client, exp, runs = mlflow_runs(cfg)
    labellings = [r for r in runs if r.data.tags.get("kind") == "pse"]
    rows = {(r["scene"], r["seed"], r["strategy"], r["round"]): float(r["accuracy"])
            for r in read_rows(path) if r["kind"] == "pse" and r["stream"] == "test"}
    logged = {(t["scene"], t["seed"], t["strategy"], t["round"]): r.data.metrics["test/accuracy"]
              for r, t in ((r, r.data.tags) for r in labellings)}
    assert logged == pytest.approx(rows)
    assert not any("cost/wall_s" in r.data.metrics for r in labellings)  # the networks' cost
    found = client.search_runs([exp.experiment_id], "tags.`scenecl.run_name` = 'smoke' and "
                               "tags.kind = 'pse' and tags.round = '0'")
    assert {r.data.tags["strategy"] for r in found} == {"pretrained", "ground_truth"}  # 1-, GT-
    assert len(found) == len(cfg.data.scenes) * len(cfg.seeds) * 2


def test_mlflow_job_params_are_what_tells_jobs_apart(full_run):
    """A job's params are its strategy, round, seed, scene, selection and its strategy's own
    settings; the whole config is the parent's config.yaml (no params)."""
    cfg, _ = full_run
    client, _, runs = mlflow_runs(cfg)
    jobs = [r for r in runs if r.data.tags.get("scenecl.kind") == "job"]
    ids = {"strategy", "round", "seed", "scene", "selection"}
    for r in jobs:
        params, tags = r.data.params, r.data.tags
        assert {k: params[k] for k in ids} == {k: tags[k] for k in ids}, r.info.run_name
        own = {"replay": "adapt.replay.", "urma": "adapt.urma."}.get(tags["strategy"])
        assert {k for k in params if k not in ids} == (
            {k for k in params if own and k.startswith(own)}), r.info.run_name
    replay = next(r for r in jobs if r.data.tags["strategy"] == "replay")
    assert replay.data.params["adapt.replay.memory_size"] == str(cfg.adapt.replay.memory_size)
    (parent,) = [r for r in runs if r.data.tags.get("scenecl.kind") == "parent"]
    assert parent.data.params == {}
    config = client.download_artifacts(parent.info.run_id, "config.yaml", str(cfg.runs_dir))
    assert Path(config).read_text() == (Path(cfg.results_dir) / "smoke" / "config.yaml").read_text()


def test_mlflow_view_of_the_run_lists_its_networks_and_labellings(full_run):
    """The saved view (an experiment tag the UI reads) searches the run's networks and
    pseudo-labels, and the documented filter (docs/results.md) is the one it saves."""
    import json

    from scenecl.benchmark.tracking.view import VIEW_TAG, compare_filter

    cfg, _ = full_run
    client, exp, runs = mlflow_runs(cfg)
    view = json.loads(exp.tags[VIEW_TAG + "scenecl-smoke"])
    state = json.loads(view["state"])
    assert state["searchFilter"] == compare_filter("smoke")
    assert "metrics.`test/accuracy`" in state["selectedColumns"]
    found = client.search_runs([exp.experiment_id], state["searchFilter"], max_results=1000)
    jobs = {r.info.run_id for r in runs if r.data.tags.get("scenecl.kind") == "job"}
    assert {r.info.run_id for r in found} == jobs
    page = (Path(__file__).parents[1] / "docs" / "results.md").read_text()
    assert compare_filter("synthetic") in page


def test_rerun_skips_finished_jobs_and_refuses_another_config(full_run, capsys):
    cfg, path = full_run
    before = path.read_text()
    run(cfg)
    assert "finished earlier" in capsys.readouterr().out
    assert path.read_text() == before
    other = cfg.model_copy(deep=True)
    other.adapt.epochs = 3
    from scenecl.benchmark.errors import UserError

    with pytest.raises(UserError, match="another config"):
        run(other)


@pytest.mark.parametrize("strategy", ["finetune", "replay", "urma", "avalanche:LwF"])
def test_a_single_strategy_run_finishes_with_its_report(smoke_cfg, strategy):
    cfg = smoke_cfg.model_copy(deep=True)
    cfg.adapt.strategies = [strategy]
    cfg.data.scenes = ["scene0000"]
    cfg.adapt.rounds = 1  # the report needs no second round
    name = strategy.replace(":", "-")
    path = run(cfg, name)
    methods = {r["method"] for r in read_rows(path)}
    assert {"1-Pred", "1-Pse", "GT-Pse"} < methods
    for f in ("table.md", "stats.md", "cost.md", "bars_accuracy.png",
              "consistency_scene0000.png", "qualitative_scene0000.png"):
        assert (path.parent / f).is_file(), f
    _, _, runs = mlflow_runs(cfg)
    parent = [r for r in runs if r.data.tags.get("scenecl.run_name") == name
              and r.data.tags.get("scenecl.kind") == "parent"]
    assert [r.info.status for r in parent] == ["FINISHED"]


@pytest.mark.no_store
def test_unreachable_tracking_server_fails_before_any_work(smoke_cfg, tmp_path, capsys):
    cfg_path = tmp_path / "cfg.yaml"
    save_config(smoke_cfg, cfg_path)
    rc = main(["run", "--config", str(cfg_path), "--tracking-uri", "http://127.0.0.1:9"])
    assert rc == 2
    err = capsys.readouterr().err
    assert "cannot reach the MLflow tracking server at http://127.0.0.1:9" in err
    assert not (tmp_path / "runs").exists()


def test_killed_run_resumes_with_identical_metrics(smoke_cfg, tmp_path, capfd):
    """SIGKILL mid-run (a process of its own), rerun: same numbers as an uninterrupted run."""
    cfg = smoke_cfg.model_copy(deep=True)
    cfg.adapt.strategies = ["replay"]
    cfg.data.scenes = ["scene0000"]
    cfg.adapt.rounds = 1  # two jobs: killed after the first
    reference = read_rows(run(cfg, "reference"))

    cfg_path = tmp_path / "cfg.yaml"
    save_config(cfg, cfg_path)
    argv = ["run", "--config", str(cfg_path), "--run-name", "killed"]
    proc = forked.start(*argv)
    jobs = tmp_path / "runs" / "killed" / "jobs"
    deadline = time.time() + 240
    with killed_on_exit(proc):
        while time.time() < deadline and len(list(jobs.glob("*.json"))) < 1:
            time.sleep(0.2)
            assert proc.poll() is None, "the run ended before it could be killed"
        proc.kill()
        proc.wait()
    assert len(list(jobs.glob("*.json"))) < len(plan(cfg, resolve_all(cfg)))
    assert scenecl(capfd, *argv).returncode == 0  # the rerun: in this process
    resumed = read_rows(tmp_path / "results" / "killed" / "metrics.csv")
    keys = ["method", "stream", "eval_scene", "accuracy", "miou", "grad_steps", "samples_seen"]
    assert [[r[k] for k in keys] for r in resumed] == [[r[k] for k in keys] for r in reference]


@pytest.mark.no_store
@pytest.mark.parametrize("override, message", [
    ("adapt.rounds={replya: 2}", "adapt.rounds: unknown strategy 'replya'"),
    ("adapt.strategies=[replay, 'avalanche:EWK']", "avalanche:EWK is neither a plugin"),
    ("adapt.replay.ratio=[3,1]", "adapt.replay.ratio 3:1 with adapt.batch_size"),
    ("adapt.plugin_args={EWC: {ewc_lambda: 1}}", "adapt.plugin_args: EWC names no strategy"),
    ("adapt.strategies=[mypkg.nowhere:make_it]", "cannot import module 'mypkg.nowhere'"),
])  # fmt: skip
def test_strategy_errors_come_before_any_work(smoke_cfg, tmp_path, capsys, override, message):
    cfg_path = tmp_path / "cfg.yaml"
    save_config(smoke_cfg, cfg_path)
    assert main(["run", "--config", str(cfg_path), override]) == 2
    assert message in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()
