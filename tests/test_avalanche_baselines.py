"""``avalanche:<Name>``: stock Avalanche plugins/strategies train one experience of the stream,
primed with the pre-trained network so that LwF and EWC regularise from the first experience."""

import pytest
import strategy_data as tiny
import torch
from avalanche.core import SupervisedPlugin

from benchmark.errors import ConfigError, UserError
from strategies import build_strategy
from strategies.avalanche_baselines import available, resolve


class PenaltyProbe(SupervisedPlugin):
    """Records, per iteration, what the plugins added to the cross-entropy before backward."""

    def __init__(self):
        super().__init__()
        self.penalties: list[float] = []

    def after_backward(self, strategy, **kwargs):
        ce = strategy._criterion(strategy.mb_output, strategy.mb_y)
        self.penalties.append(strategy.loss.item() - ce.item())


def _train(name: str, plugin_args=None, pretrain=True, epochs=2):
    """Train on 8 frames in batches of 4; the 1cycle warm-up's first step is at lr 1e-6, so the
    weights really move from the third iteration on."""
    cfg = tiny.tiny_config(epochs=epochs, plugin_args=plugin_args or {})
    probe = PenaltyProbe()
    ctx = tiny.context(cfg, plugins=[probe],
                       pretrain_data=tiny.dataset(seed=3) if pretrain else None)
    strategy = build_strategy(name, tiny.model(), ctx)
    strategy.train(tiny.experience(), eval_streams=[], shuffle=False)
    return strategy, probe.penalties


def test_resolution_of_plugins_and_strategies():
    from avalanche.training import Naive
    from avalanche.training.plugins import EWCPlugin, LwFPlugin

    assert resolve("avalanche:LwF") == ("plugin", LwFPlugin)
    assert resolve("EWC") == ("plugin", EWCPlugin)
    assert resolve("avalanche:Naive") == ("strategy", Naive)
    names = available()
    assert {"LwF", "EWC", "SynapticIntelligence", "Naive", "Cumulative"} <= set(names)
    assert "Evaluation" not in names


def test_unknown_name_is_a_user_error_listing_valid_names():
    with pytest.raises(ConfigError, match="valid names: .*LwF"):
        build_strategy("avalanche:Foo", tiny.model(), tiny.context(tiny.tiny_config()))


def test_bad_plugin_arguments_are_a_user_error():
    with pytest.raises(UserError, match=r"adapt.plugin_args.EWC.*ewc_lambda"):
        build_strategy("avalanche:EWC", tiny.model(), tiny.context(tiny.tiny_config()))


def test_lwf_is_primed_and_distils_from_the_first_experience():
    strategy, penalties = _train("avalanche:LwF")
    assert strategy.primed == ["LwFPlugin"]
    assert len(penalties) == 4
    assert penalties[-1] > 0  # after one step the student differs from the pre-trained teacher
    # the unprimed stock plugin would add nothing on a first experience
    lwf = next(p for p in strategy.plugins if type(p).__name__ == "LwFPlugin").lwf
    assert lwf.prev_classes_by_task[0] == set(range(40))
    assert lwf.alpha == pytest.approx(1 / (tiny.SIZE[0] * tiny.SIZE[1]))


def test_ewc_is_primed_on_pretraining_data_and_penalises_the_first_experience():
    strategy, penalties = _train("avalanche:EWC", {"EWC": {"ewc_lambda": 1e4}})
    assert strategy.primed == ["EWCPlugin"]
    ewc = next(p for p in strategy.plugins if type(p).__name__ == "EWCPlugin")
    imp = torch.cat([v.data.flatten() for v in ewc.importances[0].values()])
    assert imp.sum() > 0
    assert penalties[0] == pytest.approx(0.0, abs=1e-6)  # still at the pre-trained weights
    assert penalties[-1] > 0
    assert strategy.clock.train_exp_counter == 2  # pre-training + this experience
    assert set(ewc.importances) == {0, 1}  # the stock plugin added this experience's importances


def test_ewc_without_pretraining_data_cannot_be_primed():
    with pytest.raises(ValueError, match="pretrain_data"):
        _train("avalanche:EWC", {"EWC": {"ewc_lambda": 1.0}}, pretrain=False)


def test_strategy_class_and_unprimed_plugins_train_like_naive():
    strategy, penalties = _train("avalanche:Naive", epochs=1)
    assert strategy.primed == [] and penalties == pytest.approx([0.0] * 2, abs=1e-6)
    with pytest.warns(UserWarning, match="not primed"):
        strategy, penalties = _train("avalanche:SynapticIntelligence",
                                     {"SynapticIntelligence": {"si_lambda": 1.0}}, epochs=1)
    assert penalties == pytest.approx([0.0] * 2, abs=1e-6)
