"""The Avalanche stream: lazy pseudo-labelling by a frozen copy of the network, real Avalanche
streams, stock strategies with the dense evaluator, exact replay batches."""

import numpy as np
import pytest
import torch

from scenecl.benchmark.pipeline.pretraining import ensure_pretrained
from scenecl.benchmark.runtime.device import seed_everything


@pytest.fixture
def pretrained(smoke_cfg):
    from scenecl.benchmark.models.checkpoint import model_from_checkpoint

    model, _ = model_from_checkpoint(ensure_pretrained(smoke_cfg), "cpu")
    return model


@pytest.fixture
def scenario(smoke_cfg, pretrained, monkeypatch):
    """The smoke scenario of the pre-trained network, and the (scene, source) of every labelling
    it does."""
    import scenecl.benchmark.scenario as scenario_module

    calls = []
    label_with = scenario_module.label_with

    def recording(cfg, frames, model, device):
        pl = label_with(cfg, frames, model, device)
        calls.append((frames.scene, pl.source))
        return pl

    monkeypatch.setattr(scenario_module, "label_with", recording)
    sc = scenario_module.AdaptationScenario(smoke_cfg, pretrained, torch.device("cpu"))
    return sc, calls


def test_streams_and_lazy_pseudo_labels_of_a_frozen_copy(scenario, pretrained, smoke_cfg):
    from scenecl.benchmark.data.datasets import to_target
    from scenecl.benchmark.scenario import AdaptationScenario

    sc, calls = scenario
    assert set(sc.streams) == {"train", "test", "pretrain_test"}
    assert len(sc.train_stream) == len(smoke_cfg.data.scenes) == len(sc.test_stream)
    assert calls == []  # building the scenario labels nothing

    exp = sc.train_stream[0]
    first = exp.pseudo_labels.source
    assert calls == [("scene0000", first)]
    assert exp.scene == "scene0000" and exp.current_experience == 0
    assert exp.origin_stream.name == "train"
    x, y, t = exp.dataset[0]
    assert x.shape[0] == 3 and y.dtype == torch.long and t == 0
    assert y.min() >= -1 and y.max() < 40
    assert torch.equal(y, to_target(exp.pseudo_labels.adapt[0]))  # the targets: pseudo-labels

    # change the model: the scenario keeps labelling with the copy taken when it was made
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for p in pretrained.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
    again = sc.train_stream[0]
    assert calls[-1] == ("scene0000", first) and again.pseudo_labels.source == first
    assert np.array_equal(again.pseudo_labels.adapt, exp.pseudo_labels.adapt)

    # a scenario made from the changed model labels with it
    fresh = AdaptationScenario(smoke_cfg, pretrained, "cpu").train_stream[0]
    changed = fresh.pseudo_labels.source
    assert changed != first and calls[-1] == ("scene0000", changed)
    assert not np.array_equal(fresh.pseudo_labels.adapt, exp.pseudo_labels.adapt)


def test_pseudo_labels_name_their_network_by_its_weights_hash(scenario, pretrained, smoke_cfg):
    """The source is ``weights_hash`` of the network the scenario was made from, as in a job's
    pseudo-labels (the same cache entries, and a user can tell which network labelled)."""
    from scenecl.benchmark.models.checkpoint import weights_hash
    from scenecl.benchmark.pipeline.job import label_with

    sc, _ = scenario
    exp = sc.train_stream[0]
    assert exp.pseudo_labels.source == weights_hash(pretrained)
    job = label_with(smoke_cfg, sc.frames.scene("scene0000"), pretrained, "cpu")
    assert job.source == exp.pseudo_labels.source


def test_scene_experience_is_in_a_stream_of_its_own(scenario):
    from scenecl.benchmark.pipeline.experience import scene_experience

    images, labels = np.zeros((2, 64, 96, 3), np.uint8), np.ones((2, 64, 96), np.uint8)
    exp = scene_experience(images, labels, "somewhere", stream="test", note=7)
    assert exp.origin_stream.name == "test" and len(exp.origin_stream) == 1
    assert exp.current_experience == 0 and exp.scene == "somewhere" and exp.note == 7
    # in a scenario, the scenario's stream owns its experiences
    sc, _ = scenario
    second = sc.test_stream[1]
    assert second.origin_stream is sc.test_stream and second.current_experience == 1
    assert second.scene == "scene0001"


def test_gt_pseudo_labels_reproduce_ground_truth(scenario, smoke_cfg):
    from scenecl.benchmark.pipeline.job import label_with

    sc, calls = scenario
    frames = sc.frames.scene("scene0000")
    gt = label_with(smoke_cfg, frames, None, "cpu")
    assert gt.source == "gt"
    assert gt.scores["adapt"]["accuracy"] > 0.8
    assert gt.adapt.shape == frames.adapt.labels.shape and gt.adapt.dtype == np.uint8
    assert calls == []  # the scenario's frames were read, nothing was labelled by it


def test_stock_avalanche_strategy_trains_on_the_stream(scenario, pretrained):
    from avalanche.training import Naive
    from avalanche.training.plugins import LwFPlugin

    from scenecl.benchmark.data.datasets import predicted_nyu40, to_image_tensor
    from scenecl.benchmark.metrics.confusion import ConfusionMatrix
    from scenecl.benchmark.metrics.plugin import default_evaluator
    from scenecl.benchmark.scenario import IGNORE_INDEX

    sc, _ = scenario
    model = pretrained
    test = sc.frames.scene("scene0000").test

    def scores() -> ConfusionMatrix:
        """The model on the scene's test frames, outside Avalanche: one plain forward pass."""
        model.eval()
        with torch.no_grad():
            logits = model(to_image_tensor(np.asarray(test.images)))
        return ConfusionMatrix().update(predicted_nyu40(logits).numpy(), np.asarray(test.labels))

    strategy = Naive(
        model=model, optimizer=torch.optim.SGD(model.parameters(), lr=0.01),
        criterion=torch.nn.CrossEntropyLoss(ignore_index=IGNORE_INDEX), train_mb_size=4,
        train_epochs=1, eval_mb_size=8, plugins=[LwFPlugin()], evaluator=default_evaluator(),
    )  # fmt: skip
    before = [p.detach().clone() for p in model.parameters()]
    cm_before = scores()
    strategy.train(sc.train_stream[0])
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
    res = strategy.eval(sc.test_stream[:1])
    cm_after = scores()
    assert not np.array_equal(cm_before.mat, cm_after.mat)  # training changed the predictions
    # the dense evaluator scores pixels of the adapted network, as an independent count does
    expected = cm_after.compute()
    for name, key in (("Acc", "accuracy"), ("mIoU", "miou")):
        for granularity in ("Exp/eval_phase/test_stream/Exp000", "Stream/eval_phase/test_stream"):
            assert res[f"{name}_{granularity}"] == pytest.approx(expected[key], abs=1e-4)
    # ... and not those of the network before training (they differ by more than the tolerance)
    assert abs(expected["accuracy"] - cm_before.compute()["accuracy"]) > 1e-3


def test_replay_mixes_an_exact_ratio_in_every_batch(scenario, pretrained, smoke_cfg):
    from avalanche.core import SupervisedPlugin

    from scenecl.benchmark.pipeline.experience import segmentation_dataset
    from scenecl.strategies.base import StrategyContext
    from scenecl.strategies.replay import make_replay

    sc, _ = scenario
    cfg = smoke_cfg.model_copy(deep=True)
    cfg.adapt.augment.scale = (1.0, 1.0)  # keep the marker pixels where they are
    cfg.adapt.augment.hflip = False
    h, w = cfg.data.image_size
    # memory frames are all class 40 (otherprop), absent from the scene's pseudo-labels
    n_mem = 6
    memory = segmentation_dataset(
        np.zeros((n_mem, h, w, 3), np.uint8), np.full((n_mem, h, w), 40, np.uint8)
    )

    class Count(SupervisedPlugin):
        def __init__(self):
            super().__init__()
            self.per_batch = []

        def before_forward(self, strategy, **kw):
            y = strategy.mb_y.view(len(strategy.mb_y), -1)
            self.per_batch.append(((y == 39).all(1).sum().item(), len(y)))

    count = Count()
    seed_everything(0)
    ctx = StrategyContext(cfg=cfg, device=torch.device("cpu"), seed=0, memory=memory,
                          plugins=[count])  # fmt: skip
    strategy = make_replay(pretrained, ctx)
    exp = sc.train_stream[0]
    strategy.train(exp)  # full batches by default (RecipeTemplate): no drop_last needed
    b = cfg.adapt.batch_size
    assert b % 4 == 0 and cfg.adapt.replay.memory_batch_size(b) == b // 4  # ratio 4:1
    assert len(count.per_batch) == cfg.adapt.epochs * (len(exp.dataset) // b)
    assert len(exp.dataset) % b  # a partial last batch exists, and was dropped
    assert all(m == b // 4 and n == b + b // 4 for m, n in count.per_batch)
