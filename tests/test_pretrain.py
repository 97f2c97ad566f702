"""Pre-training on the smoke data: the loss falls, the network beats the majority class, results
are cached, a killed run resumes."""

from pathlib import Path

import numpy as np
import pytest
import torch

from scenecl.benchmark.config import load_config
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.metrics.confusion import ConfusionMatrix
from scenecl.benchmark.models.checkpoint import load_checkpoint
from scenecl.benchmark.models.pretrained import pretrain_dir, pretrain_key
from scenecl.benchmark.pipeline import pretraining as pretrain
from scenecl.benchmark.pipeline.pretraining import ensure_pretrained, load_pool, poly_lr, train
from scenecl.benchmark.tracking.tracker import tracking_uri


def test_poly_lr():
    assert poly_lr(0, 100, 1e-3, 1e-6, 0.9) == pytest.approx(1e-3)
    assert poly_lr(100, 100, 1e-3, 1e-6, 0.9) == pytest.approx(1e-6)
    assert poly_lr(500, 100, 1e-3, 1e-6, 0.9) == pytest.approx(1e-6)  # past the horizon
    mid = poly_lr(50, 100, 1e-3, 0.0, 0.9)
    assert mid == pytest.approx(1e-3 * 0.5**0.9)


def test_cache_key_ignores_adaptation_settings():
    base = load_config("configs/smoke.yaml")
    # a subset of the generated adaptation scenes leaves the pool as it is: the same network
    same = load_config("configs/smoke.yaml", ["data.frame_step=3", "adapt.epochs=7",
                                              "data.cache_dir=/elsewhere",
                                              "pretrain.num_workers=2", "data.scenes=[scene0000]"])
    assert pretrain_key(base) == pretrain_key(same)
    for change in ("pretrain.lr=0.01", "model.aux=true", "data.image_size=[32,64]",
                   "synthetic.seed=1", "data.scenes=[scene0000,scene0010]"):  # a pool room
        assert pretrain_key(load_config("configs/smoke.yaml", [change])) != pretrain_key(base)


def test_pretrain_learns_logs_and_is_cached(smoke_cfg):
    smoke_cfg.pretrain.epochs = 3  # a pre-training of its own: logged in this test's store
    path = ensure_pretrained(smoke_cfg, tracking_uri=tracking_uri(smoke_cfg))
    assert path == pretrain_dir(smoke_cfg) / "model.pt" and path.is_file()
    assert not (path.parent / "last.pt").exists()
    ckpt = load_checkpoint(path)
    hist = ckpt["metrics"]["history"]
    assert len(hist) == smoke_cfg.pretrain.epochs
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    src = ckpt["metrics"]["source_test"]
    assert 0.0 < src["accuracy"] <= 1.0 and 0.0 <= src["miou"] <= 1.0

    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{(Path(smoke_cfg.runs_dir) / 'mlflow.db').resolve()}")
    exp = client.get_experiment_by_name("scenecl").experiment_id
    (run,) = client.search_runs([exp], f"tags.pretrain_key = '{pretrain_key(smoke_cfg)}'")
    assert run.info.status == "FINISHED" and run.data.tags["scenecl.kind"] == "pretrain"
    assert ckpt["extra"]["mlflow_run_id"] == run.info.run_id  # what runs link to
    assert run.data.params["pretrain.batch_size"] == str(smoke_cfg.pretrain.batch_size)
    # the jobs' keys, <stream>/<metric>: its test scores in the jobs' generalization column
    assert set(run.data.metrics) == {"pretrain_train/loss", "pretrain_train/lr",
                                     "cost/epoch_seconds", "pretrain_test/accuracy",
                                     "pretrain_test/miou", "pretrain_test/mean_class_accuracy"}
    losses = client.get_metric_history(run.info.run_id, "pretrain_train/loss")
    assert [m.value for m in losses] == pytest.approx([h["train_loss"] for h in hist])
    accuracy = client.get_metric_history(run.info.run_id, "pretrain_test/accuracy")
    assert [m.value for m in accuracy] == pytest.approx([h["test_accuracy"] for h in hist])

    mtime = path.stat().st_mtime_ns
    assert ensure_pretrained(smoke_cfg) == path and path.stat().st_mtime_ns == mtime  # reused

    smoke_cfg.model.pretrained_checkpoint = str(path)
    assert ensure_pretrained(smoke_cfg) == path
    smoke_cfg.data.image_size = (32, 64)
    with pytest.raises(UserError, match="image_size"):
        ensure_pretrained(smoke_cfg)


def test_smoke_pretraining_beats_the_majority_class(smoke_cfg):
    # the smoke preset must learn: if its network only predicted the most frequent class, every
    # adaptation method would score like 1-Pred and no end-to-end test could tell them apart
    src = load_checkpoint(ensure_pretrained(smoke_cfg))["metrics"]["source_test"]
    labels = np.asarray(load_pool(smoke_cfg)[1].labels)  # the pre-training test split
    ids, counts = np.unique(labels[labels > 0], return_counts=True)
    majority = np.where(labels > 0, ids[counts.argmax()], 0).astype(np.uint8)
    base = ConfusionMatrix().update(majority, labels).compute()
    assert len(ids) >= 5 and base["accuracy"] < 0.5  # a test split with several classes
    assert src["accuracy"] > base["accuracy"] + 0.10, (src["accuracy"], base["accuracy"])
    assert src["miou"] > max(3 * base["miou"], base["miou"] + 0.08), (src["miou"], base["miou"])


def test_killed_run_resumes_from_last(smoke_cfg, tmp_path, monkeypatch):
    cfg = smoke_cfg
    cfg.pretrain.epochs = 2  # killed after epoch 1, resumed for epoch 2: no need for all ten
    cfg.pretrain.log_mlflow = False  # not part of the cache key
    # the straight run: the cached pre-training of this config
    reference = load_checkpoint(ensure_pretrained(cfg))

    real_save = pretrain.save_checkpoint

    def save_then_die(path, *args, **kwargs):
        real_save(path, *args, **kwargs)
        if path.name == "last.pt":
            raise KeyboardInterrupt  # killed right after the first epoch's checkpoint

    monkeypatch.setattr(pretrain, "save_checkpoint", save_then_die)
    with pytest.raises(KeyboardInterrupt):
        train(cfg, tmp_path / "killed")
    last = load_checkpoint(tmp_path / "killed" / "last.pt")
    assert last["epoch"] == 1
    monkeypatch.setattr(pretrain, "save_checkpoint", real_save)

    resumed = load_checkpoint(train(cfg, tmp_path / "killed"))
    # same config, same seed: the resumed run ends exactly where the straight run does
    assert [h["train_loss"] for h in resumed["metrics"]["history"]] == pytest.approx(
        [h["train_loss"] for h in reference["metrics"]["history"]], rel=1e-5)
    for k, v in reference["state_dict"].items():
        torch.testing.assert_close(resumed["state_dict"][k], v, rtol=1e-4, atol=1e-5)


def test_the_pretraining_run_retries_its_store_then_says_which_failed(tmp_path, monkeypatch,
                                                                        caplog):
    from servers import free_port

    from scenecl.benchmark.tracking import tracker as tracking

    monkeypatch.setattr(tracking, "RETRY_WAIT_S", 0.01)
    cfg = load_config("smoke", [f"runs_dir={tmp_path / 'runs'}"])
    # a gone run (a rerun after the store lost it) is not resumed: a new run takes its place
    run = pretrain.PretrainRun(tracking.tracking_uri(cfg), cfg, "k", run_id="0" * 32)
    assert run.run_id != "0" * 32 and "is gone" in caplog.text
    # a store that does not answer: one TrackingError naming it, after the retries
    uri = f"http://127.0.0.1:{free_port()}"
    calls, real = [], tracking.experiment_id
    monkeypatch.setattr(tracking, "experiment_id", lambda *a: calls.append(a) or real(*a))
    with pytest.raises(tracking.TrackingError, match=f"MLflow tracking at {uri} failed to open"):
        pretrain.PretrainRun(uri, cfg, "k", None)
    assert len(calls) == tracking.RETRIES
    # marking a failed pre-training's run killed is best effort: its own error is reported
    run.uri, run.client = uri, tracking.client(uri)
    run.killed()
    assert "failed to mark the pre-training's run killed" in caplog.text


def test_a_scripts_pretraining_makes_no_tracking_store(smoke_root, tmp_path, monkeypatch):
    """A library call pre-trains without MLflow: no ``mlflow.db`` in the runs folder, the
    current folder or anywhere else, until a tracking URI is given."""
    home, elsewhere = tmp_path / "home", tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.setenv("SCENECL_HOME", str(home))
    monkeypatch.chdir(elsewhere)
    # a pre-training of its own (one epoch); the runs folder is the preset's, relative
    cfg = load_config("smoke", [f"data.root={smoke_root}", f"data.cache_dir={tmp_path / 'cache'}",
                                "pretrain.epochs=1"])
    assert load_checkpoint(ensure_pretrained(cfg))["extra"]["mlflow_run_id"] is None
    assert not list(tmp_path.rglob("mlflow.db")) and not list(tmp_path.rglob("mlruns"))
    assert not (home / "runs").exists() and list(elsewhere.iterdir()) == []
