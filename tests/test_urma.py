"""URMA: the class-balanced confident mask, the loss pieces, gradients of the auxiliary
decoders, source-freeness; the oracle best-epoch selection (a plugin on any strategy) and
``adapt`` with URMA's two checkpoint selections."""

import copy
import dataclasses
from types import SimpleNamespace

import numpy as np
import pytest
import strategy_data as tiny
import torch
import torch.nn.functional as F
from avalanche.core import SupervisedPlugin

from scenecl.benchmark.data.datasets import IGNORE_INDEX
from scenecl.benchmark.models.prediction import score_model
from scenecl.benchmark.pipeline.adaptation import adapt
from scenecl.strategies.registry import BUILTIN
from scenecl.strategies.selection import BestEpochSelection, cpu_state
from scenecl.strategies.spec import LAST, ORACLE_BEST_EPOCH, StrategySpec
from scenecl.strategies.urma import confident_pseudo_labels, make_urma, urma_loss_terms


class LrProbe(SupervisedPlugin):
    """Learning rates of the (model, auxiliary decoders) param groups at every update."""

    def __init__(self):
        super().__init__()
        self.steps: list[tuple[float, float]] = []

    def before_update(self, strategy, **kwargs):
        self.steps.append(tuple(g["lr"] for g in strategy.optimizer.param_groups))


class EpochWeights(SupervisedPlugin):
    """The model's weights after every training epoch."""

    def __init__(self):
        super().__init__()
        self.states: list[dict] = []

    def after_training_epoch(self, strategy, **kwargs):
        self.states.append(cpu_state(strategy.model))


def _params(module) -> dict:
    return {k: v.detach().clone() for k, v in module.state_dict().items()}


def _same(a: dict, b: dict) -> bool:
    assert a.keys() == b.keys()
    return all(torch.equal(a[k], b[k]) for k in a)


def _forced_scores(monkeypatch, accuracies: list[float]) -> None:
    """The oracle selection scores epoch i with ``accuracies[i]`` instead of scoring the model."""
    it = iter(accuracies)

    def fake_score_model(model, images, labels, batch_size=16, device=None):
        acc = next(it)
        return SimpleNamespace(compute=lambda: {"accuracy": acc, "miou": acc / 2})

    monkeypatch.setattr("scenecl.strategies.selection.score_model", fake_score_model)


def _urma_config(epochs: int = 2):
    cfg = tiny.tiny_config()
    cfg.adapt.urma.aux_decoders = 2
    cfg.adapt.urma.epochs = epochs
    cfg.adapt.urma.lr = 0.05  # big steps: the epochs differ
    return cfg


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


def test_confident_mask_breaks_ties_by_position():
    # tied confidences within a class: the later pixels rank as more confident, so of the
    # tied pixels the last ones are kept (the order of a stable sort by class, confidence)
    prob = torch.empty(1, 2, 2, 5)
    prob[0, :, 0] = torch.tensor([0.75, 0.25])[:, None]  # row 0: class 0, all at 0.75
    prob[0, :, 1] = torch.tensor([0.6, 0.4])[:, None]  # row 1: class 0 at 0.6
    ign = IGNORE_INDEX
    assert confident_pseudo_labels(prob, 0.4).tolist() == [[[ign, 0, 0, 0, 0], [ign] * 5]]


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
    """URMA adapted by ``adapt`` with its spec: 2 epochs of 2 steps, the oracle selection scoring
    every epoch on held-out frames; the built strategy and per-epoch weights are recorded."""
    cfg = _urma_config()
    model = tiny.model()
    initial = _params(model)
    built = {}

    def factory(m, ctx):
        built["strategy"] = make_urma(m, ctx)
        built["heads_before"] = _params(built["strategy"].aux_decoders)
        return built["strategy"]

    spec = dataclasses.replace(BUILTIN["urma"], factory=factory)
    lrs, weights = LrProbe(), EpochWeights()
    oracle = tiny.scene_frames(seed=1)
    adapted = adapt(model, tiny.experience(), spec, tiny.context(cfg, plugins=[lrs, weights]),
                    oracle_frames=oracle)
    strategy = built["strategy"]
    selection = next(p for p in strategy.plugins if isinstance(p, BestEpochSelection))
    return SimpleNamespace(cfg=cfg, model=model, initial=initial, strategy=strategy,
                           heads_before=built["heads_before"], lr_steps=lrs.steps,
                           epoch_states=weights.states, adapted=adapted, selection=selection,
                           oracle=oracle)


def test_urma_trains_its_auxiliary_heads_and_keeps_the_model_plain(trained):
    cfg, model, strategy = trained.cfg, trained.model, trained.strategy
    heads_before = trained.heads_before
    after = _params(strategy.aux_decoders)
    changed = [k for k in heads_before if heads_before[k].dtype.is_floating_point
               and not torch.equal(heads_before[k], after[k])]
    assert any(k.endswith("weight") for k in changed)
    assert set(model.state_dict()) == set(tiny.model().state_dict())  # no auxiliary decoders
    lr_steps = trained.lr_steps
    assert len(lr_steps) == 4 and trained.adapted.cost["grad_steps"] == 4
    assert trained.adapted.cost["samples_seen"] == 16
    assert lr_steps[0][0] == pytest.approx(cfg.adapt.urma.lr)
    assert all(b[0] < a[0] for a, b in zip(lr_steps[:-1], lr_steps[1:], strict=True))  # poly decay
    for main, aux in lr_steps:
        assert aux == pytest.approx(cfg.adapt.urma.aux_lr_mult * main)
    u = cfg.adapt.urma
    assert len(strategy.epoch_losses) == 2
    for m in strategy.epoch_losses:
        assert set(m) == {"loss", "ce", "entropy", "uncertainty"}
        for k, v in m.items():
            assert np.isfinite(v) and 0 < v < 1e6, k
        assert m["loss"] == pytest.approx(
            m["ce"] + u.lambda_ent * m["entropy"] + u.lambda_unc * m["uncertainty"], rel=1e-5)


def test_urma_is_source_free():
    """Different targets in the experience, same images: the very same weights."""
    from scenecl.benchmark.pipeline.experience import scene_experience

    cfg = tiny.tiny_config()
    cfg.adapt.urma.aux_decoders = 1
    weights, targets = [], []
    initial = _params(tiny.model())
    for label_seed in (0, 5):
        images, _ = tiny.frames(seed=0)
        _, labels = tiny.frames(seed=label_seed)
        targets.append(labels)
        model = tiny.model()
        torch.manual_seed(1)
        make_urma(model, tiny.context(cfg)).train(scene_experience(images, labels, "s"),
                                                  shuffle=False)
        weights.append(_params(model))
    assert not np.array_equal(targets[0], targets[1])  # the experiences' targets differ
    assert _same(weights[0], weights[1])
    assert any(not torch.equal(initial[k], weights[0][k]) for k in initial)  # it did train


def test_best_epoch_selection_keeps_the_weights_of_the_best_epoch(trained):
    sel, states = trained.selection, trained.epoch_states
    assert [s["epoch"] for s in sel.epoch_scores] == [1, 2] and len(states) == 2
    assert not _same(states[0], states[1])  # the two epochs' weights differ
    # each epoch's score is that of the weights after the epoch
    for score, state in zip(sel.epoch_scores, states, strict=True):
        net = tiny.model()
        net.load_state_dict(state)
        m = score_model(net, trained.oracle.test.images, trained.oracle.test.labels).compute()
        assert (score["accuracy"], score["miou"]) == pytest.approx((m["accuracy"], m["miou"]))
    accs = [s["accuracy"] for s in sel.epoch_scores]
    best = 1 + accs.index(max(accs))
    assert sel.best_epoch == best
    assert _same(sel.best_state, states[best - 1])
    assert trained.adapted.epoch_scores == sel.epoch_scores


def test_adapt_returns_both_selections_and_keeps_the_oracle_one(trained):
    adapted, model = trained.adapted, trained.model
    assert BUILTIN["urma"].selections == (ORACLE_BEST_EPOCH, LAST)
    assert set(adapted.states) == {ORACLE_BEST_EPOCH, LAST}
    assert _same(adapted.states[LAST], trained.epoch_states[-1])
    assert _same(adapted.states[ORACLE_BEST_EPOCH], trained.selection.best_state)
    assert _same(_params(model), adapted.states[ORACLE_BEST_EPOCH])  # the spec's first
    assert not _same(adapted.states[LAST], trained.initial)  # it trained
    # the states are copies: changing the model leaves them as they are
    last = {k: v.clone() for k, v in adapted.states[LAST].items()}
    with torch.no_grad():
        next(model.parameters()).add_(1.0)
    assert _same(adapted.states[LAST], last)
    model.load_state_dict(adapted.states[ORACLE_BEST_EPOCH])


@pytest.mark.parametrize(("accuracies", "best"), [([0.9, 0.1], 1), ([0.1, 0.9], 2),
                                                  ([0.5, 0.5], 1)])  # a tie keeps the earlier
def test_adapt_keeps_the_best_epoch_not_the_last(monkeypatch, accuracies, best):
    _forced_scores(monkeypatch, accuracies)
    model, weights = tiny.model(), EpochWeights()
    adapted = adapt(model, tiny.experience(), BUILTIN["urma"],
                    tiny.context(_urma_config(), plugins=[weights]),
                    oracle_frames=tiny.scene_frames(seed=1))
    assert [s["accuracy"] for s in adapted.epoch_scores] == accuracies
    first, last = weights.states
    assert not _same(first, last)  # the two epochs' weights differ, unconditionally
    assert _same(adapted.states[LAST], last)
    assert _same(adapted.states[ORACLE_BEST_EPOCH], weights.states[best - 1])
    assert _same(_params(model), weights.states[best - 1])
    assert _same(_params(model), last) == (best == 2)


def test_best_epoch_selection_is_a_plugin_of_any_strategy(monkeypatch):
    """On fine-tuning: it keeps the best epoch, leaves training alone, resets per experience."""
    from scenecl.strategies.finetune import make_finetune

    _forced_scores(monkeypatch, [0.7, 0.2, 0.1, 0.3])
    cfg = tiny.tiny_config(epochs=2)
    trained = []
    for with_selection in (True, False):
        model, weights = tiny.model(), EpochWeights()
        selection = BestEpochSelection(*tiny.frames(seed=1))
        assert selection.best_state is None and selection.best_epoch is None  # nothing yet
        plugins = [weights, selection] if with_selection else [weights]
        torch.manual_seed(1)
        strategy = make_finetune(model, tiny.context(cfg, plugins=plugins))
        strategy.train(tiny.experience(), shuffle=False)
        trained.append((_params(model), weights, selection, strategy))
    (final, weights, selection, strategy), (plain_final, _, _, _) = trained
    assert _same(final, plain_final)  # scoring after every epoch does not change training
    assert selection.best_epoch == 1 and _same(selection.best_state, weights.states[0])
    assert not _same(selection.best_state, final)  # the model keeps its last weights
    # a new experience starts a new selection
    strategy.train(tiny.experience(seed=2), shuffle=False)
    assert [s["accuracy"] for s in selection.epoch_scores] == [0.1, 0.3]
    assert selection.best_epoch == 2 and _same(selection.best_state, _params(strategy.model))


def test_the_oracle_selection_needs_the_test_frames():
    model = tiny.model()
    ctx = tiny.context(_urma_config())
    with pytest.raises(ValueError, match="oracle-best-epoch"):
        adapt(model, tiny.experience(), BUILTIN["urma"], ctx)
    assert _same(_params(model), _params(tiny.model()))  # nothing trained
    with pytest.raises(ValueError, match="selections"):
        StrategySpec("mine", make_urma, label="Mine", selections=("first",))
    with pytest.raises(ValueError, match="selections"):
        StrategySpec("mine", make_urma, label="Mine", selections=())
