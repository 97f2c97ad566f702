"""Confusion-matrix scores against hand-computed values, and the Avalanche plugin metric."""

import numpy as np
import pytest
import torch

from scenecl.benchmark.data.datasets import IGNORE_INDEX, to_nyu40, to_target
from scenecl.benchmark.metrics.confusion import ConfusionMatrix

# 9 pixels; target 0 = unlabeled (ignored), pred 0 = undefined (wrong unless ignored).
# Class 5 is predicted but absent from the target; class 4 is absent from both.
TARGET = np.array([1, 1, 1, 2, 2, 0, 3, 3, 0], np.uint8)
PRED = np.array([1, 1, 2, 2, 0, 1, 3, 5, 0], np.uint8)


def test_scores_by_hand():
    s = ConfusionMatrix().update(PRED, TARGET).compute()
    # 7 labelled pixels, 4 correct (pixels 0, 1, 3, 6); the undefined pixel 4 counts as wrong
    assert s["pixels"] == 7
    assert s["accuracy"] == pytest.approx(4 / 7)
    # class 1: TP 2, FN 1, FP 0 (the pred-1 pixel on target 0 is ignored)
    # class 2: TP 1, FN 1 (undefined), FP 1; class 3: TP 1, FN 1 (pred 5), FP 0
    assert s["per_class_iou"] == pytest.approx({1: 2 / 3, 2: 1 / 3, 3: 1 / 2})
    assert set(s["per_class_iou"]) == {1, 2, 3}  # absent classes 4 and 5 are not averaged
    assert s["miou"] == pytest.approx((2 / 3 + 1 / 3 + 1 / 2) / 3)
    assert s["mean_class_accuracy"] == pytest.approx((2 / 3 + 1 / 2 + 1 / 2) / 3)
    assert s["coverage"] == pytest.approx(6 / 7)


def test_ignore_undefined():
    s = ConfusionMatrix().update(PRED, TARGET).compute(ignore_undefined=True)
    assert s["pixels"] == 6
    assert s["accuracy"] == pytest.approx(4 / 6)
    # class 2 loses its undefined miss: TP 1, FN 0, FP 1
    assert s["per_class_iou"] == pytest.approx({1: 2 / 3, 2: 1 / 2, 3: 1 / 2})
    assert s["miou"] == pytest.approx((2 / 3 + 1 / 2 + 1 / 2) / 3)
    assert s["coverage"] == pytest.approx(6 / 7)


def test_torch_merge_and_reset():
    whole = ConfusionMatrix().update(PRED.reshape(3, 3), TARGET.reshape(3, 3))
    a = ConfusionMatrix().update(torch.from_numpy(PRED[:4]), torch.from_numpy(TARGET[:4]))
    b = ConfusionMatrix().update(PRED[4:], torch.from_numpy(TARGET[4:]))
    np.testing.assert_array_equal((a + b).mat, whole.mat)
    a.merge(b)
    np.testing.assert_array_equal(a.mat, whole.mat)
    a.reset()
    assert a.mat.sum() == 0
    assert a.compute()["accuracy"] == 0.0 and a.compute()["miou"] == 0.0


def test_rejects_bad_input():
    with pytest.raises(ValueError, match="NYU40 ids"):
        ConfusionMatrix().update(np.array([41]), np.array([1]))
    with pytest.raises(ValueError, match="NYU40 ids"):
        ConfusionMatrix().update(torch.tensor([-1]), torch.tensor([1]))
    with pytest.raises(ValueError, match="shape"):
        ConfusionMatrix().update(np.zeros(3, np.uint8), np.zeros(4, np.uint8))


def test_target_encoding_round_trip():
    ids = np.array([0, 1, 40], np.uint8)
    t = to_target(ids)
    assert t.dtype == torch.long and t.tolist() == [IGNORE_INDEX, 0, 39]
    assert to_nyu40(t).tolist() == ids.tolist()


@pytest.mark.filterwarnings("ignore:No loggers specified")
def test_plugin_metric_in_evaluation_plugin():
    from avalanche.benchmarks.scenarios.dataset_scenario import DatasetExperience
    from avalanche.benchmarks.scenarios.generic_scenario import EagerCLStream
    from avalanche.benchmarks.utils import AvalancheDataset
    from avalanche.training import Naive
    from avalanche.training.plugins import EvaluationPlugin
    from torch.utils.data import TensorDataset

    from scenecl.benchmark.metrics.plugin import segmentation_metrics

    class Oracle(torch.nn.Module):
        """Logits that predict the NYU40 id stored in the image's first channel."""

        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(()))

        def forward(self, x):
            ids = x[:, 0].long()
            return torch.nn.functional.one_hot((ids - 1).clamp(min=0), 40).permute(0, 3, 1, 2)\
                .float() + self.w

    target_ids = torch.from_numpy(TARGET).view(1, 3, 3).repeat(2, 1, 1)
    pred_ids = torch.from_numpy(PRED).view(1, 3, 3).repeat(2, 1, 1)
    pred_ids[pred_ids == 0] = 4  # the network has no "undefined": predict a wrong class
    images = pred_ids.float().unsqueeze(1).repeat(1, 3, 1, 1)
    data = AvalancheDataset([TensorDataset(images, to_target(target_ids))])
    exp = DatasetExperience(dataset=data, current_experience=0)
    stream = EagerCLStream("test", [exp])
    evaluator = EvaluationPlugin(*segmentation_metrics(experience=True, stream=True), loggers=[])
    model = Oracle()
    strategy = Naive(model=model, optimizer=torch.optim.SGD(model.parameters(), lr=0.0),
                     criterion=torch.nn.CrossEntropyLoss(ignore_index=IGNORE_INDEX),
                     eval_mb_size=1, evaluator=evaluator, device="cpu")
    results = strategy.eval(stream)
    expected = ConfusionMatrix().update(pred_ids, target_ids).compute()
    exp_keys = {k.split("/")[0]: v for k, v in results.items() if "/Exp000" in k}
    assert exp_keys["Acc_Exp"] == pytest.approx(4 / 7) == pytest.approx(expected["accuracy"])
    assert exp_keys["mIoU_Exp"] == pytest.approx(expected["miou"])
    stream_keys = {k.split("/")[0]: v for k, v in results.items() if "_Stream" in k}
    assert stream_keys == pytest.approx({"Acc_Stream": 4 / 7, "mIoU_Stream": expected["miou"]})


def test_epoch_loss_is_avalanches_with_one_read_per_epoch():
    """The evaluator's epoch loss (summed on the device, read once per epoch) against
    Avalanche's own (a float per step) on the same training, a last batch smaller than the
    others: the same name and value, the sample-weighted mean of the steps' losses."""
    from avalanche.benchmarks.scenarios.dataset_scenario import DatasetExperience
    from avalanche.benchmarks.scenarios.generic_scenario import EagerCLStream
    from avalanche.benchmarks.utils import AvalancheDataset
    from avalanche.core import SupervisedPlugin
    from avalanche.evaluation.metrics import loss_metrics
    from avalanche.training import Naive
    from avalanche.training.plugins import EvaluationPlugin
    from torch.utils.data import TensorDataset

    from scenecl.benchmark.metrics.plugin import EpochLoss

    class Steps(SupervisedPlugin):
        def __init__(self):
            super().__init__()
            self.seen = []

        def after_training_iteration(self, strategy, **kwargs):
            self.seen.append((float(strategy.loss), len(strategy.mb_y)))

    def train(metric):
        torch.manual_seed(0)
        data = AvalancheDataset([TensorDataset(torch.randn(10, 3), torch.randint(0, 4, (10,)))])
        model, steps = torch.nn.Linear(3, 4), Steps()
        evaluator = EvaluationPlugin(metric, loggers=[])
        Naive(model=model, optimizer=torch.optim.SGD(model.parameters(), lr=0.1),
              criterion=torch.nn.CrossEntropyLoss(), train_mb_size=4, train_epochs=2,
              evaluator=evaluator, plugins=[steps], device="cpu",
              ).train(EagerCLStream("train", [DatasetExperience(dataset=data,
                                                                 current_experience=0)]))
        return evaluator.get_last_metrics(), steps.seen

    ours, seen = train(EpochLoss())
    theirs, _ = train(loss_metrics(epoch=True)[0])
    last_epoch = seen[3:]
    assert [n for _, n in last_epoch] == [4, 4, 2]
    assert list(ours) == list(theirs) and len(ours) == 1
    (name,) = ours
    assert name.startswith("Loss_Epoch/train_phase/")
    expected = sum(v * n for v, n in last_epoch) / 10
    assert ours[name] == pytest.approx(expected, rel=1e-6) == pytest.approx(theirs[name])


# -- scenecl evaluate -------------------------------------------------------------------------
def _evaluate(capsys, **kw):
    import argparse
    import json

    from scenecl.benchmark.cli.evaluate import cli

    args = argparse.Namespace(pred=None, checkpoint=None, split=None, ignore_undefined=False,
                              json=True,
                              config=None, overrides=[])
    vars(args).update(kw)
    assert cli(args) == 0
    return json.loads(capsys.readouterr().out)


def test_evaluate_prediction_folder(smoke_cfg, tmp_path, capsys):
    from PIL import Image

    from scenecl.benchmark.data.scannet import ScanNetScene
    from scenecl.benchmark.errors import BadFrameError

    scene = ScanNetScene(f"{smoke_cfg.data.root}/scans/scene0000_00")
    names = scene.frames[:3]
    pred_dir = tmp_path / "pred"
    pred_dir.mkdir()
    undefined = 0
    labelled = 0
    for n in names:
        gt = scene.label(n)
        pred = gt.copy()
        pred[:8] = 0  # a band the "map" left undefined
        undefined += int((gt[:8] > 0).sum())
        labelled += int((gt > 0).sum())
        Image.fromarray(pred).save(pred_dir / f"{n}.png")
    s = _evaluate(capsys, pred=str(pred_dir), scene=str(scene.dir))
    assert s["frames"] == 3 and s["pixels"] == labelled
    assert s["accuracy"] == pytest.approx(1 - undefined / labelled)
    assert s["coverage"] == pytest.approx(1 - undefined / labelled)
    s = _evaluate(capsys, pred=str(pred_dir), scene=str(scene.dir), ignore_undefined=True)
    assert s["accuracy"] == 1.0 and s["miou"] == 1.0 and s["pixels"] == labelled - undefined
    assert all(0 < int(k) <= 40 for k in s["per_class_iou"])

    Image.fromarray(np.zeros((*scene.color_size, 3), np.uint8)).save(pred_dir / f"{names[0]}.png")
    with pytest.raises(BadFrameError, match=f"{names[0]}.png.*colours"):
        _evaluate(capsys, pred=str(pred_dir), scene=str(scene.dir))


def test_evaluate_checkpoint(smoke_cfg, capsys):
    from scenecl.benchmark.data.scannet import ScanNetScene
    from scenecl.benchmark.pipeline.pretraining import ensure_pretrained

    scene = ScanNetScene(f"{smoke_cfg.data.root}/scans/scene0001_00")
    s = _evaluate(capsys, checkpoint=str(ensure_pretrained(smoke_cfg)), scene=str(scene.dir))
    assert s["frames"] == len(scene.frames) and s["coverage"] == 1.0
    assert 0.0 < s["accuracy"] <= 1.0 and 0.0 < s["miou"] <= 1.0


def test_scores_are_cached_by_weights_frames_and_threads(smoke_cfg, tmp_path, monkeypatch):
    """A network scored once on the same frames, with the same device kind and thread count,
    reads its scores back (the same Measurement); any of the four changed is scored anew."""
    from dataclasses import replace

    from scenecl.benchmark.data.frames import FrameStore
    from scenecl.benchmark.models.checkpoint import model_from_checkpoint
    from scenecl.benchmark.pipeline import evaluation
    from scenecl.benchmark.pipeline.pretraining import ensure_pretrained

    model, _ = model_from_checkpoint(ensure_pretrained(smoke_cfg), "cpu")
    pool = FrameStore(smoke_cfg).pretrain("test")
    assert pool.key  # read from the frame cache
    stream = evaluation.EvalStream("pretrain_test", "pretrain", pool.images, pool.labels, pool.key)
    scored = []
    real = evaluation.score_model
    monkeypatch.setattr(evaluation, "score_model",
                        lambda *a, **k: scored.append(1) or real(*a, **k))
    cache = tmp_path / "scores"
    kw = dict(strategy="pretrained", round=0, selection="last", device="cpu", cache_dir=cache)
    first = evaluation.evaluate(model, [stream], **kw)
    again = evaluation.evaluate(model, [stream], **kw)
    assert len(scored) == 1 and again == first
    assert all(isinstance(i, int) for i in again[0].scores["per_class_iou"])
    threads = torch.get_num_threads()
    torch.set_num_threads(threads + 1)
    try:
        evaluation.evaluate(model, [stream], **kw)
    finally:
        torch.set_num_threads(threads)
    assert len(scored) == 2
    evaluation.evaluate(model, [replace(stream, frames_key="")], **kw)  # not cacheable
    assert len(scored) == 3 and len(list(cache.iterdir())) == 2
    with torch.no_grad():
        next(model.parameters()).add_(1e-3)
    evaluation.evaluate(model, [stream], **kw)
    assert len(scored) == 4
    for path in cache.iterdir():  # unreadable entries: scored again
        path.write_text("{not json")
    evaluation.evaluate(model, [stream], **kw)
    assert len(scored) == 5
