"""The online protocol: every online strategy end to end on the smoke stream, frozen against
``scenecl evaluate``, a kill mid-stream, TENT's parameters, CoTTA's restore, and the errors."""

import csv
import json
from pathlib import Path

import forked
import numpy as np
import pytest
import torch
from in_process import scenecl
from servers import killed_on_exit

from scenecl.benchmark.config import load_config, save_config
from scenecl.benchmark.models.pretrained import pretrained_path
from scenecl.benchmark.pipeline.experience import scene_experience
from scenecl.benchmark.pipeline.online import ONLINE, PREQUENTIAL
from scenecl.strategies.base import StrategyContext
from scenecl.strategies.cotta import Teacher
from scenecl.strategies.tent import make_tent

STRATEGIES = ["frozen", "tent", "cotta", "finetune", "replay"]


def rows(path) -> list[dict]:
    with open(path) as f:
        return list(csv.DictReader(f))


def of(table, **match) -> list[dict]:
    return [r for r in table if all(r[k] == str(v) for k, v in match.items())]


def test_every_online_strategy_streams_each_scene_end_to_end(smoke_online):
    cfg, metrics = smoke_online
    table = rows(metrics)
    assert {r["protocol"] for r in table} == {"online"}
    k, steps, batch = cfg.online.chunk, cfg.online.steps, cfg.adapt.batch_size
    assert cfg.online.strategies == STRATEGIES
    for scene in cfg.data.scenes:
        frozen = of(table, strategy="frozen", scene=scene, stream=PREQUENTIAL)[0]
        for s in STRATEGIES:
            mine = of(table, strategy=s, scene=scene)
            chunks = of(mine, stream=ONLINE)
            n = int(chunks[0]["train_frames"])
            chunk_count = -(-n // k)
            # one row per chunk, at the frames seen so far, in the stream's order
            assert [int(r["step"]) for r in chunks] == [min(n, k * (i + 1))
                                                        for i in range(chunk_count)], s
            whole = of(mine, stream=PREQUENTIAL)
            assert len(whole) == 1, s
            # the whole stream pools the chunks' pixels
            assert sum(int(r["pixels"]) for r in chunks) == int(whole[0]["pixels"]), s
            assert {r["stream"] for r in mine} == {ONLINE, PREQUENTIAL, "test", "pretrain_test"}
            grad = int(whole[0]["grad_steps"])
            if s == "frozen":
                assert grad == 0
            elif s in ("tent", "cotta"):
                assert grad == chunk_count  # one step on each chunk (the papers' setting)
            else:
                assert grad == chunk_count * steps
                assert int(whole[0]["samples_seen"]) >= grad * batch
            if s != "frozen":  # each adaptation changes what the robot predicted
                assert whole[0]["accuracy"] != frozen["accuracy"], s
    timings = rows(metrics.parent / "timings.csv")
    for t in timings:
        if not t["job"].startswith("pretrained"):
            assert float(t["predict_ms"]) > 0
            assert (float(t["adapt_ms"]) > 0) == (not t["job"].startswith("frozen"))
            assert (float(t["integrate_ms"]) > 0) == t["job"].startswith(("finetune", "replay"))


def test_the_prequential_scores_are_in_mlflow_by_frame_index(smoke_online):
    from mlflow.tracking import MlflowClient

    cfg, metrics = smoke_online
    client = MlflowClient(f"sqlite:///{Path(cfg.runs_dir).resolve() / 'mlflow.db'}")
    exp = client.get_experiment_by_name("scenecl")
    run = [r for r in client.search_runs([exp.experiment_id])
           if r.data.tags.get("strategy") == "replay" and r.data.tags.get("scene") == "scene0000"]
    assert len(run) == 1
    history = client.get_metric_history(run[0].info.run_id, f"{ONLINE}/accuracy")
    expected = of(rows(metrics), strategy="replay", scene="scene0000", stream=ONLINE)
    assert sorted((m.step, round(m.value, 6)) for m in history) == \
        [(int(r["step"]), round(float(r["accuracy"]), 6)) for r in expected]


def test_frozen_scores_the_stream_as_scenecl_evaluate_scores_the_frames(smoke_online, tmp_path,
                                                                         capsys):
    cfg, metrics = smoke_online
    path = tmp_path / "cfg.yaml"
    save_config(cfg, path)
    frozen = of(rows(metrics), strategy="frozen", scene="scene0001", stream=PREQUENTIAL)[0]
    out = scenecl(capsys, "evaluate", "--checkpoint", pretrained_path(cfg, 0), "--scene",
                  "scene0001", "--split", "adapt", "--config", path, "--json")
    assert out.returncode == 0, out.stderr
    scores = json.loads(out.stdout)
    assert scores["pixels"] == int(frozen["pixels"])
    # the stream predicts chunk by chunk, evaluate 16 frames at a time: the convolutions' sums
    # run in another order, which moves a few pixels (of ~10^5) between two wrong classes
    assert scores["accuracy"] == pytest.approx(float(frozen["accuracy"]), abs=1e-4)
    assert scores["miou"] == pytest.approx(float(frozen["miou"]), abs=1e-4)


def test_an_online_run_killed_mid_stream_reruns_to_the_same_metrics(smoke_online, smoke_root,
                                                                     smoke_cache, tmp_path):
    from conftest import smoke_config

    done, metrics = smoke_online
    cfg = smoke_config(smoke_root, smoke_cache, tmp_path, "protocol=online",
                       "online.strategies=[replay]", "data.scenes=[scene0000]")
    path = tmp_path / "cfg.yaml"
    save_config(cfg, path)
    # the process kills itself at replay's second chunk: no clean-up runs, as under SIGKILL
    kill = ("import os, signal\n"
            "from scenecl.benchmark.pipeline import online\n"
            "adapt, calls = online.Learner.adapt, []\n"
            "def dying(self, *a):\n"
            "    calls.append(1)\n"
            "    if len(calls) == 2:\n"
            "        os.kill(os.getpid(), signal.SIGKILL)\n"
            "    return adapt(self, *a)\n"
            "online.Learner.adapt = dying\n"
            "from scenecl.benchmark.cli import main\n"
            f"main(['run', '--config', {str(path)!r}])\n")
    proc = forked.start(code=kill)
    with killed_on_exit(proc):
        err = proc.communicate(timeout=600)[1]
    assert proc.returncode == -9, err
    jobs = Path(cfg.runs_dir) / "smoke" / "jobs"
    assert not (jobs / "replay__scene0000__r1__s0.json").exists()  # it died inside the stream
    assert scenecl(None, "run", "--config", path).returncode == 0
    again = of(rows(Path(cfg.results_dir) / "smoke" / "metrics.csv"), strategy="replay")
    whole = of(rows(metrics), strategy="replay", scene="scene0000")
    assert again and again == whole


def _model():
    from scenecl.benchmark.models.registry import build_model

    torch.manual_seed(0)
    return build_model(load_config("smoke").model)


def _chunk(n=4, h=64, w=96, seed=0):
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 255, (n, h, w, 3), dtype=np.uint8)
    return images, scene_experience(images, np.zeros((n, h, w), np.uint8), "scene")


def test_tent_changes_only_the_batch_norms_affine_parameters():
    # a large step: at the paper's 2.5e-4 some updates are below float32's resolution at 1.0
    cfg = load_config("smoke", ["protocol=online", "adapt.tent.lr=0.5"])
    model = _model()
    before = {k: v.clone() for k, v in model.state_dict().items()}
    bn_affine = {f"{n}.{p}" for n, m in model.named_modules()
                 if isinstance(m, torch.nn.BatchNorm2d) for p in ("weight", "bias")}
    tent = make_tent(model, StrategyContext(cfg=cfg, device=torch.device("cpu"), seed=0))
    images, chunk = _chunk()
    tent.predict_frames(images)
    tent.train(chunk)
    after = model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    params = {k for k, _ in model.named_parameters()}
    assert changed & params == bn_affine  # every affine parameter moved, nothing else did
    assert changed - params <= {k for k in before if "running_" in k or "num_batches" in k}


def test_cottas_restore_and_teacher_follow_their_factors():
    student = _model()
    source = {k: torch.zeros_like(v) for k, v in student.state_dict().items()}

    class Step:  # what the plugin reads of the template after an update
        model = student

    kept = Teacher(student, source, ema=1.0, restore=0.0, seed=0)
    teacher_before = {k: v.clone() for k, v in kept.model.state_dict().items()}
    student_before = {k: v.clone() for k, v in student.state_dict().items()}
    kept.after_update(Step())
    assert all(torch.equal(v, student.state_dict()[k]) for k, v in student_before.items())
    assert all(torch.equal(v, kept.model.state_dict()[k]) for k, v in teacher_before.items()
               if "running" not in k and "num_batches" not in k)
    reset = Teacher(student, source, ema=0.0, restore=1.0, seed=0)
    reset.after_update(Step())
    # the teacher took the student's weights (EMA 0), then the student went back to source
    for name, p in student.named_parameters():
        assert torch.equal(p, torch.zeros_like(p)), name
        assert torch.equal(dict(reset.model.named_parameters())[name], student_before[name])


@pytest.mark.parametrize(("override", "expected"), [
    ("online.chunck=3", "unknown key 'online.chunck'"),
    ("online.chunk=99", "online.chunk 99 is larger than sequence scene0000_00 of scene0000"),
    ("online.strategies=[urma]", "online.strategies: urma runs in protocol independent or "
                                 "sequential, not online"),
])
def test_bad_online_settings_are_one_line_before_any_job(smoke_cfg, tmp_path, capsys, override,
                                                        expected):
    path = tmp_path / "cfg.yaml"
    save_config(smoke_cfg, path)
    out = scenecl(capsys, "run", "--config", path, "protocol=online", override)
    assert out.returncode == 2, out.stderr
    lines = [line for line in out.stderr.strip().splitlines() if "error" in line]
    assert len(lines) == 1 and expected in lines[0] and "Traceback" not in out.stderr, out.stderr
    assert not list(Path(smoke_cfg.runs_dir).glob("*/jobs/*.json"))


def test_test_time_adaptation_is_online_only(smoke_cfg):
    from scenecl.benchmark.errors import ConfigError
    from scenecl.strategies.registry import resolve_all

    cfg = smoke_cfg.model_copy(deep=True)
    cfg.adapt.strategies = ["tent"]
    with pytest.raises(ConfigError, match="adapt.strategies: tent runs in protocol online, not "
                                          "independent"):
        resolve_all(cfg)


def test_sequential_online_scenes_chain_and_replay_keeps_their_samples(smoke_root, smoke_cache,
                                                                       tmp_path):
    from conftest import smoke_config

    from scenecl.benchmark.pipeline.job import Job, dependency
    from scenecl.benchmark.runs.runner import Runner
    from scenecl.benchmark.tracking.tracker import default_tracking_uri
    from scenecl.strategies.registry import resolve_all

    cfg = smoke_config(smoke_root, smoke_cache, tmp_path, "protocol=online",
                       "online.scenes=sequential", "online.strategies=[replay]",
                       "adapt.replay.scene_memory_size=4")
    specs = resolve_all(cfg)
    a, b = cfg.data.scenes
    assert dependency(cfg, specs, Job("replay", b, 1, 0)) == Job("replay", a, 1, 0)
    runner = Runner(cfg, "smoke", default_tracking_uri(cfg.runs_dir), specs)
    assert runner.inputs(Job("replay", b, 1, 0)).scene_memory == [
        runner.memory_path(Job("replay", a, 1, 0))]
    metrics = runner.run()
    table = rows(metrics)
    # after each scene's stream, every scene's test frames are scored: a row of the matrix
    for scene, step in ((a, 0), (b, 1)):
        tests = of(table, strategy="replay", scene=scene, stream="test")
        assert sorted(r["eval_scene"] for r in tests) == sorted(cfg.data.scenes)
        assert {r["step"] for r in tests} == {str(step)}
    with np.load(runner.memory_path(Job("replay", a, 1, 0))) as kept:
        assert len(kept["images"]) == 4 and kept["labels"].max() > 0
    assert of(rows(metrics.parent / "sequential.csv"), strategy="replay", kind="bwt")
