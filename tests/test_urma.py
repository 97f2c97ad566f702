"""URMA: the class-balanced confident mask, the loss pieces, gradients of the auxiliary
decoders, source-freeness, and the best/last epoch weights."""

import copy

import pytest
import strategy_data as tiny
import torch
import torch.nn.functional as F
from avalanche.core import SupervisedPlugin

from benchmark.datasets import IGNORE_INDEX
from strategies.urma import confident_pseudo_labels, make_urma, urma_loss_terms


class LrProbe(SupervisedPlugin):
    """Learning rates of the (model, auxiliary decoders) param groups at every update."""

    def __init__(self):
        super().__init__()
        self.steps: list[tuple[float, float]] = []

    def before_update(self, strategy, **kwargs):
        self.steps.append(tuple(g["lr"] for g in strategy.optimizer.param_groups))


def _params(module) -> dict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def test_confident_mask_keeps_the_top_fraction_of_every_class():
    torch.manual_seed(0)
    logits = torch.randn(3, 6, 20, 30) * 3
    logits[:, 0] += 2  # an unbalanced batch: class 0 dominates, others are rare
    prob = logits.softmax(1)
    conf, label = prob.max(1)
    pseudo = confident_pseudo_labels(prob, 0.2)
    kept = pseudo != IGNORE_INDEX
    assert torch.equal(pseudo[kept], label[kept])
    for c in label.unique():
        in_class = label == c
        n, k = int(in_class.sum()), int((kept & in_class).sum())
        assert k == max(1, round(0.2 * n)), (int(c), n, k)
        dropped = in_class & ~kept
        if dropped.any():
            assert conf[kept & in_class].min() >= conf[dropped].max()
    # every class of the batch keeps pseudo-labels, also the rare ones
    assert set(pseudo[kept].unique().tolist()) == set(label.unique().tolist())


def test_confident_mask_top_one_keeps_everything():
    prob = torch.rand(2, 4, 8, 8).softmax(1)
    assert (confident_pseudo_labels(prob, 1.0) != IGNORE_INDEX).all()


def test_loss_terms_are_finite_and_reach_every_decoder():
    model = tiny.model()
    heads = torch.nn.ModuleList(copy.deepcopy(model.classifier) for _ in range(2))
    x = torch.rand(2, 3, *tiny.SIZE)
    feats = model.encode(x)
    main_low = model.decode(feats, None)
    main = model.decode(feats, x.shape[-2:])
    aux = [model.decode(F.dropout2d(feats, 0.5, training=True), None, head=h) for h in heads]
    assert aux[0].shape == main_low.shape and main_low.shape[-1] == x.shape[-1] // 8
    terms = urma_loss_terms(main, main_low, aux, 0.2)
    assert set(terms) == {"ce", "entropy", "uncertainty"}
    for name, v in terms.items():
        assert torch.isfinite(v) and v > 0, name
    sum(terms.values()).backward()
    for h in heads:
        grads = [p.grad for p in h.parameters()]
        assert all(g is not None for g in grads) and any(g.abs().sum() > 0 for g in grads)
    assert model.classifier[-1].weight.grad.abs().sum() > 0


@pytest.fixture(scope="module")
def trained():
    """URMA trained for 2 epochs (2 steps each) with per-epoch evaluation on a test experience."""
    cfg = tiny.tiny_config()
    cfg.adapt.urma.aux_decoders = 2
    cfg.adapt.urma.epochs = 2
    cfg.adapt.urma.lr = 0.05  # big steps: the epochs differ
    model = tiny.model()
    lrs = LrProbe()
    strategy = make_urma(model, tiny.context(cfg, eval_streams=[tiny.experience(seed=1)],
                                             plugins=[lrs]))
    heads_before = _params(strategy.aux_decoders)
    with pytest.raises(RuntimeError):
        strategy.load_best()  # nothing trained yet
    strategy.train(tiny.experience(), eval_streams=[])
    return cfg, model, strategy, heads_before, lrs.steps, _params(model)


def test_urma_trains_its_auxiliary_heads_and_keeps_the_model_plain(trained):
    cfg, model, strategy, heads_before, lr_steps, _ = trained
    after = _params(strategy.aux_decoders)
    changed = [k for k in heads_before if heads_before[k].dtype.is_floating_point
               and not torch.equal(heads_before[k], after[k])]
    assert any(k.endswith("weight") for k in changed)
    assert set(model.state_dict()) == set(tiny.model().state_dict())  # no auxiliary decoders
    assert len(lr_steps) == 4
    assert lr_steps[0][0] == pytest.approx(cfg.adapt.urma.lr)
    assert all(b[0] < a[0] for a, b in zip(lr_steps[:-1], lr_steps[1:], strict=True))  # poly decay
    for main, aux in lr_steps:
        assert aux == pytest.approx(cfg.adapt.urma.aux_lr_mult * main)
    for m in strategy.epoch_metrics:
        for k in ("loss", "ce", "entropy", "uncertainty", "accuracy", "miou"):
            assert m[k] == m[k] and abs(m[k]) < 1e6, k  # finite
        assert 0.0 <= m["accuracy"] <= 1.0 and list(m["streams"]) == ["eval0/0"]


def test_urma_is_source_free():
    """Different targets in the experience, same images: the very same weights."""
    cfg = tiny.tiny_config()
    cfg.adapt.urma.aux_decoders = 1
    weights = []
    initial = _params(tiny.model())
    for label_seed in (0, 5):
        images, _ = tiny.frames(seed=0)
        _, labels = tiny.frames(seed=label_seed)
        from avalanche.benchmarks.scenarios.dataset_scenario import DatasetExperience

        from benchmark.scenario import segmentation_dataset

        exp = DatasetExperience(dataset=segmentation_dataset(images, labels))
        model = tiny.model()
        torch.manual_seed(1)
        make_urma(model, tiny.context(cfg)).train(exp, eval_streams=[], shuffle=False)
        weights.append(_params(model))
    assert all(torch.equal(weights[0][k], weights[1][k]) for k in weights[0])
    assert any(not torch.equal(initial[k], weights[0][k]) for k in initial)  # it did train


def test_best_and_last_epoch_weights_are_selectable(trained):
    _, model, strategy, _, _, final = trained
    metrics = strategy.epoch_metrics
    assert [m["epoch"] for m in metrics] == [1, 2]
    accs = [m["accuracy"] for m in metrics]
    assert strategy.best_epoch == 1 + accs.index(max(accs))
    assert strategy.load_best() == strategy.best_epoch
    best = _params(model)
    assert all(torch.equal(best[k], strategy.tracker.best_state[k]) for k in best)
    assert strategy.load_last() == 2
    assert all(torch.equal(final[k], v) for k, v in _params(model).items())
    epoch1 = strategy.tracker.best_state if strategy.best_epoch == 1 else None
    if epoch1 is not None:  # the two epochs' weights differ
        assert any(not torch.equal(epoch1[k], final[k]) for k in final)
    with pytest.raises(ValueError):
        strategy.load_weights("first")
