"""Every strategy steps its optimizer: its network's weights move. The check is shown to catch a
strategy whose optimizer does not step (its step does nothing)."""

import pytest
import strategy_data as tiny
import torch

from scenecl.benchmark.pipeline.adaptation import adapt
from scenecl.strategies.registry import BUILTIN, resolve

# the offline ones here; the online protocol's test-time adaptation in the test after these
STRATEGIES = [*(n for n, s in BUILTIN.items() if "independent" in s.protocols),
              "avalanche:LwF", "avalanche:EWC"]
TEST_TIME = [n for n, s in BUILTIN.items() if s.targets == "unlabelled" and s.adapts]


def trained_weights_moved(name: str, **adapt_settings) -> bool:
    """Adapt a tiny network with strategy ``name``; did any parameter change? (Buffers such as
    batch-norm statistics move without an optimizer step: only parameters count.)"""
    cfg = tiny.tiny_config(plugin_args={"EWC": {"ewc_lambda": 1.0}}, **adapt_settings)
    model = tiny.model()
    before = [p.detach().clone() for p in model.parameters()]
    ctx = tiny.context(cfg, memory=tiny.dataset(8, seed=3), pretrain_data=tiny.dataset(8, seed=3))
    adapt(model, tiny.experience(8), resolve(name), ctx, oracle_frames=tiny.scene_frames())
    return any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))


@pytest.mark.parametrize("name", STRATEGIES)
def test_every_strategy_updates_the_network(name):
    assert trained_weights_moved(name)


def test_the_check_catches_an_optimizer_that_does_not_step(monkeypatch):
    with monkeypatch.context() as m:  # an optimizer whose step does nothing
        m.setattr(torch.optim.SGD, "step", lambda self, closure=None: None)
        for name in STRATEGIES:
            assert not trained_weights_moved(name), name


def tta_weights_moved(name: str) -> bool:
    """Adapt a tiny network on one unlabelled chunk with test-time strategy ``name``."""
    cfg = tiny.tiny_config()
    cfg.protocol, cfg.online.chunk = "online", 4
    model = tiny.model()
    before = [p.detach().clone() for p in model.parameters()]
    template = resolve(name).build(model, tiny.context(cfg))
    images, _ = tiny.frames(4)
    template.predict_frames(images)
    template.train(tiny.experience(4))
    return any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))


@pytest.mark.parametrize("name", TEST_TIME)
def test_test_time_adaptation_updates_the_network_only_by_its_optimizer(name, monkeypatch):
    assert TEST_TIME == ["tent", "cotta"]
    assert tta_weights_moved(name)
    with monkeypatch.context() as m:  # SGD (TENT) and Adam (CoTTA) that do not step
        m.setattr(torch.optim.SGD, "step", lambda self, closure=None: None)
        m.setattr(torch.optim.Adam, "step", lambda self, closure=None: None)
        assert not tta_weights_moved(name)

