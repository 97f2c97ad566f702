"""``avalanche:<Name>``: stock Avalanche plugins/strategies train one experience of the stream,
primed with the pre-trained network so that LwF and EWC regularise from the first experience."""

import pytest
import strategy_data as tiny
import torch
from avalanche.core import SupervisedPlugin

from scenecl.benchmark.errors import ConfigError, UserError
from scenecl.strategies import StrategySpec
from scenecl.strategies.avalanche_baselines import available, resolve
from scenecl.strategies.registry import resolve as resolve_spec
from scenecl.strategies.registry import resolve_all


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
    strategy = resolve_spec(name).build(tiny.model(), ctx)
    strategy.train(tiny.experience(), shuffle=False)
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
    # the benchmark's view: a spec with the shared recipe's single round-able "last" network
    spec = resolve_spec("avalanche:LwF")
    assert isinstance(spec, StrategySpec) and spec.name == "avalanche:LwF"
    assert spec.label == "LwF" and spec.selections == ("last",)
    assert spec.map_rounds and not spec.needs_memory and not spec.primary


def _config(strategies, plugin_args=None, **adapt):
    """The tiny config running ``strategies``, one round each (the default ``rounds`` names
    replay, which not every run here has)."""
    cfg = tiny.tiny_config(**{"rounds": 1, **adapt})
    cfg.adapt.strategies = list(strategies)
    cfg.adapt.plugin_args = plugin_args or {}
    return cfg


def test_unknown_name_is_a_user_error_listing_valid_names():
    with pytest.raises(ConfigError, match="valid names: .*LwF"):
        resolve_spec("avalanche:Foo")
    # before any job: the whole run's strategies are validated together
    with pytest.raises(ConfigError, match="valid names: .*LwF"):
        resolve_all(_config(["replay", "avalanche:Foo"]))
    with pytest.raises(ConfigError, match="unknown strategy 'foo'.*avalanche:<Name>"):
        resolve_all(_config(["replay", "foo"]))
    with pytest.raises(ConfigError, match="listed more than once"):
        resolve_all(_config(["avalanche:LwF", "avalanche:LwF"]))


def test_bad_plugin_arguments_are_a_user_error():
    assert set(resolve_all(_config(["avalanche:EWC"], {"EWC": {"ewc_lambda": 1.0}}))) == {
        "avalanche:EWC"}  # fmt: skip
    # a required argument missing
    with pytest.raises(UserError, match=r"adapt.plugin_args.EWC.*ewc_lambda"):
        resolve_all(_config(["avalanche:EWC"]))
    # an argument the plugin (or strategy class) does not take
    with pytest.raises(ConfigError, match=r"adapt.plugin_args.EWC.*bogus"):
        resolve_all(_config(["avalanche:EWC"], {"EWC": {"ewc_lambda": 1.0, "bogus": 2}}))
    # arguments of a strategy that is not in the run
    with pytest.raises(ConfigError, match=r"adapt.plugin_args: LwF names no strategy"):
        resolve_all(_config(["avalanche:EWC"], {"EWC": {"ewc_lambda": 1.0}, "LwF": {}}))


def test_bad_arguments_of_a_strategy_class_are_a_user_error():
    """Avalanche's strategy classes take ``**kwargs`` (passed up to their base templates): an
    argument none of them takes must fail here too, not when a job builds the strategy."""
    assert resolve_all(_config(["avalanche:Naive"], {"Naive": {"eval_every": 1}}))
    with pytest.raises(UserError, match=r"adapt.plugin_args.Naive.*bogus"):
        resolve_all(_config(["avalanche:Naive"], {"Naive": {"bogus": 2}}))


def test_a_bad_strategy_fails_before_any_job_of_the_run(tmp_path):
    from scenecl.benchmark.runs.runner import Runner

    cfg = _config(["replay", "avalanche:EWC"])  # EWC without its ewc_lambda
    cfg.runs_dir, cfg.results_dir = str(tmp_path / "runs"), str(tmp_path / "results")
    with pytest.raises(UserError, match=r"adapt.plugin_args.EWC.*ewc_lambda"):
        Runner(cfg, "bad", f"sqlite:///{tmp_path / 'mlflow.db'}")
    assert not (tmp_path / "runs").exists() and not (tmp_path / "results").exists()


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
