"""``scenecl bench train``'s stage timing sits in the real loops: one record per training step,
every stage of it charged (the plugins are around the others, augmentation included), and an
unbenchmarked loop unchanged."""

import pytest
import torch

from scenecl.benchmark.bench.train_pipeline import TrainLoops
from scenecl.benchmark.stage_clock import STAGES, StageClock

TIMED = ("data", "augment", "forward", "backward", "step", "metrics")


@pytest.fixture
def loops(smoke_cfg):
    return TrainLoops(smoke_cfg, torch.device("cpu"), warmup=1, iterations=4)


def test_a_clock_charges_every_second_once():
    clock = StageClock()
    clock.start()
    for _ in range(3):
        clock.lap("data")
        clock.lap("forward")
        clock.end_iteration()
    clock.lap("epoch_end")
    clock.flush()
    assert len(clock.iterations) == 3
    assert set(clock.iterations[-1]) == {"data", "forward", "epoch_end"}
    summary = clock.summary(warmup=1, samples=4)
    assert summary["steps"] == 2 and set(summary["stages_ms"]) == set(STAGES)


@pytest.mark.parametrize("strategy", ["finetune", "replay", "urma"])
def test_adaptation_stages_cover_every_step(loops, strategy, monkeypatch):
    records = []
    monkeypatch.setattr(StageClock, "summary", lambda self, w, n: records.append(self) or {})
    loops.pipeline_adapt(strategy)
    (clock,) = records
    a = loops.cfg.adapt
    steps = len(loops.scene.adapt) // a.batch_size
    epochs = -(-(loops.warmup + loops.iterations) // steps)
    assert len(clock.iterations) == epochs * steps
    for it in clock.iterations:
        assert all(it.get(s, 0.0) > 0 for s in TIMED), it
    assert any(it.get("epoch_end", 0.0) > 0 for it in clock.iterations)


def test_pretraining_stages_cover_every_step(loops, monkeypatch):
    records = []
    monkeypatch.setattr(StageClock, "summary", lambda self, w, n: records.append(self) or {})
    loops.pipeline_pretrain()
    (clock,) = records
    assert len(clock.iterations) >= loops.warmup + loops.iterations
    for it in clock.iterations:
        assert all(it.get(s, 0.0) > 0 for s in TIMED), it

