"""``scenecl bench train``'s stage timing sits in the real loops: one record per training step,
every stage of it charged (the plugins are around the others, augmentation included), and an
unbenchmarked loop unchanged."""

import pytest
import torch

from scenecl.benchmark.bench.train_pipeline import TrainLoops
from scenecl.benchmark.runtime.stage_clock import STAGES, StageClock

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



def test_ratios_pair_each_repeat_with_its_own_bare_step():
    """A machine that speeds up between repeats does not make the best of one loop meet the
    best of another: 40/50 and 80/100 are 0.8, not 80/100 against a bare best of 100."""
    from scenecl.benchmark.bench.train import BARE_OF, bound_ratios

    runs = {f"{side}_{loop}": [50.0, 100.0, 75.0] for loop in BARE_OF
            for side in ("bare_for", "pipeline")}
    runs["pipeline_finetune"] = [40.0, 60.0, 60.0]  # 0.8, 0.6, 0.8
    runs["bare_for_urma"] = [60.0, 80.0, 75.0]  # the bare step's best: 100, in finetune's pair
    best = {k: {"img_s": 100.0} for k in set(BARE_OF.values())}
    best |= {k: {"img_s": max(v)} for k, v in runs.items() if k.startswith("pipeline_")}
    out = bound_ratios(best, runs)
    assert out["pipeline"]["finetune"]["ratio"] == 0.8 and out["pipeline_pretrain_ratio"] == 1.0
    assert out["pipeline_adapt_worst"] == "finetune" and out["pipeline_adapt_ratio"] == 0.8
    assert out["pipeline"]["urma"]["ratio"] == 1.0 and out["pipeline"]["urma"]["bare_img_s"] == 80
    assert out["bare_step_img_s"] == 100.0


def test_each_pipeline_runs_next_to_its_bare_step_in_alternating_order():
    from scenecl.benchmark.bench.train import timed_pairs

    calls = []

    class Loops:  # the TrainLoops interface, recording the order of the calls
        def replayed(self):
            return 2

        def bare_adapt(self, replayed=0):
            calls.append(f"bare_adapt{replayed or ''}")
            return 10.0

        def bare_pretrain(self):
            calls.append("bare_pretrain")
            return 10.0

        def pipeline_pretrain(self):
            calls.append("pretrain")
            return {"img_s": 9.0}

        def pipeline_adapt(self, strategy):
            calls.append(strategy)
            return {"img_s": 8.0}

    runs, best = {}, {}
    for repeat in range(2):
        timed_pairs(Loops(), repeat, runs, best)
    assert calls == ["bare_pretrain", "pretrain", "bare_adapt", "finetune", "bare_adapt2", "replay",
                     "bare_adapt", "urma",
                     "pretrain", "bare_pretrain", "finetune", "bare_adapt", "replay", "bare_adapt2",
                     "urma", "bare_adapt"]
    assert runs["bare_for_replay"] == [10.0, 10.0] and runs["pipeline_urma"] == [8.0, 8.0]
    assert best["bare_step"] == {"img_s": 10.0} and best["pipeline_pretrain"] == {"img_s": 9.0}
