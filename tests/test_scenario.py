"""The Avalanche stream: lazy pseudo-labelling, real Avalanche streams, exact replay batches."""

import numpy as np
import pytest
import torch

from benchmark.device import seed_everything
from benchmark.pretrain import ensure_pretrained


@pytest.fixture
def scenario(smoke_cfg):
    from benchmark.checkpoint import model_from_checkpoint
    from benchmark.scenario import AdaptationScenario

    model, _ = model_from_checkpoint(ensure_pretrained(smoke_cfg), "cpu")
    holder = {"model": model, "calls": []}
    sc = AdaptationScenario(
        smoke_cfg, lambda: holder["model"], torch.device("cpu"),
        on_pseudo_labels=lambda pl: holder["calls"].append(pl.source),
    )  # fmt: skip
    return sc, holder


def test_streams_and_lazy_pseudo_labels(scenario, smoke_cfg):
    from benchmark.scenario import weights_hash

    sc, holder = scenario
    assert set(sc.streams) == {"train", "test", "pretrain_test"}
    assert len(sc.train_stream) == len(smoke_cfg.data.scenes) == len(sc.test_stream)
    assert holder["calls"] == []  # building the scenario labels nothing

    exp = sc.train_stream[0]
    first = weights_hash(holder["model"])
    assert holder["calls"] == [first] and exp.pseudo_labels.source == first
    x, y, t = exp.dataset[0]
    assert x.shape[0] == 3 and y.dtype == torch.long and t == 0
    assert y.min() >= -1 and y.max() < 40

    # change the model: the next access labels with the weights of that moment
    with torch.no_grad():
        for p in holder["model"].parameters():
            p.add_(0.05 * torch.randn_like(p))
    again = sc.train_stream[0]
    assert holder["calls"][-1] == weights_hash(holder["model"]) != first
    assert again.pseudo_labels.source != first


def test_gt_pseudo_labels_reproduce_ground_truth(scenario):
    sc, _ = scenario
    frames = sc.scene_frames("scene0000")
    gt = sc.pseudo_labels(frames, ground_truth=True)
    assert gt.scores["adapt"]["accuracy"] > 0.8
    assert gt.adapt.shape == frames.adapt.labels.shape and gt.adapt.dtype == np.uint8


def test_stock_avalanche_strategy_trains_on_the_stream(scenario, smoke_cfg):
    from avalanche.training import Naive
    from avalanche.training.plugins import EvaluationPlugin, LwFPlugin

    from benchmark.plugin_metrics import segmentation_metrics

    sc, holder = scenario
    model = holder["model"]
    evaluator = EvaluationPlugin(*segmentation_metrics(experience=True))
    strategy = Naive(
        model=model, optimizer=torch.optim.SGD(model.parameters(), lr=0.01),
        criterion=torch.nn.CrossEntropyLoss(ignore_index=-1), train_mb_size=4, train_epochs=1,
        eval_mb_size=8, plugins=[LwFPlugin()], evaluator=evaluator,
    )  # fmt: skip
    before = [p.detach().clone() for p in model.parameters()]
    strategy.train(sc.train_stream[0])
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))
    res = strategy.eval(sc.test_stream[:1])
    accs = [v for k, v in res.items() if k.startswith("Top1_Acc_Exp") or "Acc" in k]
    assert accs and all(0.0 <= v <= 1.0 for v in accs)


def test_replay_mixes_an_exact_ratio_in_every_batch(scenario, smoke_cfg):
    from avalanche.core import SupervisedPlugin

    from benchmark.scenario import segmentation_dataset
    from strategies.base import StrategyContext
    from strategies.replay import make_replay

    sc, holder = scenario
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
    from avalanche.training.plugins import EvaluationPlugin

    ctx.evaluator = EvaluationPlugin()
    strategy = make_replay(holder["model"], ctx)
    strategy.train(sc.train_stream[0], drop_last=True)
    b = cfg.adapt.batch_size
    assert count.per_batch and all(m == b // 4 and n == b + b // 4 for m, n in count.per_batch)
