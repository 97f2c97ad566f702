"""Pre-training on the smoke data: the loss falls, results are cached, a killed run resumes."""

import pytest
import torch

from benchmark import pretrain
from benchmark.checkpoint import load_checkpoint
from benchmark.config import load_config
from benchmark.errors import UserError
from benchmark.pretrain import ensure_pretrained, poly_lr, pretrain_dir, pretrain_key, train


def test_poly_lr():
    assert poly_lr(0, 100, 1e-3, 1e-6, 0.9) == pytest.approx(1e-3)
    assert poly_lr(100, 100, 1e-3, 1e-6, 0.9) == pytest.approx(1e-6)
    assert poly_lr(500, 100, 1e-3, 1e-6, 0.9) == pytest.approx(1e-6)  # past the horizon
    mid = poly_lr(50, 100, 1e-3, 0.0, 0.9)
    assert mid == pytest.approx(1e-3 * 0.5**0.9)


def test_cache_key_ignores_adaptation_settings():
    base = load_config("configs/smoke.yaml")
    same = load_config("configs/smoke.yaml", ["data.frame_step=3", "adapt.epochs=7",
                                              "data.cache_dir=/elsewhere",
                                              "pretrain.num_workers=2"])
    assert pretrain_key(base) == pretrain_key(same)
    for change in ("pretrain.lr=0.01", "model.aux=true", "data.image_size=[32,64]",
                   "synthetic.seed=1", "data.scenes=[scene0000]"):
        assert pretrain_key(load_config("configs/smoke.yaml", [change])) != pretrain_key(base)


def test_pretrain_learns_logs_and_is_cached(smoke_cfg):
    path = ensure_pretrained(smoke_cfg)
    assert path == pretrain_dir(smoke_cfg) / "model.pt" and path.is_file()
    assert not (path.parent / "last.pt").exists()
    ckpt = load_checkpoint(path)
    hist = ckpt["metrics"]["history"]
    assert len(hist) == smoke_cfg.pretrain.epochs
    assert hist[-1]["train_loss"] < hist[0]["train_loss"]
    src = ckpt["metrics"]["source_test"]
    assert 0.0 < src["accuracy"] <= 1.0 and 0.0 <= src["miou"] <= 1.0

    from mlflow.tracking import MlflowClient

    client = MlflowClient(f"sqlite:///{(path.parents[2] / 'mlflow.db').resolve()}")
    exp = client.get_experiment_by_name("pretrain").experiment_id
    (run,) = client.search_runs([exp], f"tags.pretrain_key = '{pretrain_key(smoke_cfg)}'")
    assert run.info.status == "FINISHED"
    assert run.data.params["pretrain.batch_size"] == str(smoke_cfg.pretrain.batch_size)
    losses = client.get_metric_history(run.info.run_id, "train_loss")
    assert [m.value for m in losses] == pytest.approx([h["train_loss"] for h in hist])

    mtime = path.stat().st_mtime_ns
    assert ensure_pretrained(smoke_cfg) == path and path.stat().st_mtime_ns == mtime  # reused

    smoke_cfg.model.pretrained_checkpoint = str(path)
    assert ensure_pretrained(smoke_cfg) == path
    smoke_cfg.model.num_classes = 20
    with pytest.raises(UserError, match="num_classes"):
        ensure_pretrained(smoke_cfg)


def test_killed_run_resumes_from_last(smoke_cfg, tmp_path, monkeypatch):
    # the straight run: the cached pre-training of this config (MLflow logging does not change it)
    reference = load_checkpoint(ensure_pretrained(smoke_cfg))
    cfg = smoke_cfg
    cfg.pretrain.log_mlflow = False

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
