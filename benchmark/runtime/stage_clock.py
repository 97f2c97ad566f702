"""Wall time per stage of a training loop (data, augment, forward, backward, step, metrics,
other), for ``scenecl bench train``'s ``pipeline`` figures.

A loop calls :meth:`StageClock.lap` after each stage: the time since the previous lap is charged
to that stage, so every second between :meth:`StageClock.start` and the last lap is counted
once. On CUDA each lap synchronises first (a stage's kernels are charged to it, not to the next
host-side wait); that is why the production loops take ``clock=None`` unless benchmarked.
"""

from __future__ import annotations

import time
from collections import defaultdict

import torch

STAGES = ("data", "augment", "forward", "backward", "step", "metrics", "other", "epoch_end")


class StageClock:
    def __init__(self, device: torch.device | None = None):
        self.sync = device is not None and device.type == "cuda"
        self.iterations: list[dict[str, float]] = []  # seconds per stage, one dict per step
        self._open: dict[str, float] = defaultdict(float)
        self._t: float | None = None

    def start(self) -> None:
        """Start (or restart after a pause) counting from now."""
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        if self.sync:
            torch.cuda.synchronize()
        t = time.perf_counter()
        if self._t is not None:
            self._open[stage] += t - self._t
        self._t = t

    def end_iteration(self) -> None:
        self.iterations.append(dict(self._open))
        self._open = defaultdict(float)

    def flush(self) -> None:
        """Charge the laps after the last iteration (an epoch's end) to that iteration."""
        if self.iterations:
            for stage, seconds in self._open.items():
                self.iterations[-1][stage] = self.iterations[-1].get(stage, 0.0) + seconds
        self._open = defaultdict(float)

    def summary(self, warmup: int, samples: int) -> dict:
        """Images/s and seconds per step by stage over the iterations after ``warmup`` (each
        of ``samples`` images)."""
        steady = self.iterations[warmup:]
        if not steady:
            raise ValueError(f"{len(self.iterations)} iterations timed, {warmup} are warm-up")
        per_stage = {s: sum(it.get(s, 0.0) for it in steady) / len(steady) for s in STAGES}
        step_s = sum(per_stage.values())
        return {"img_s": round(samples / step_s, 2), "step_ms": round(1e3 * step_s, 2),
                "stages_ms": {s: round(1e3 * v, 2) for s, v in per_stage.items()},
                "steps": len(steady)}


class _NoClock:
    """What an unbenchmarked loop times with: nothing."""

    def start(self) -> None:
        pass

    def lap(self, stage: str) -> None:
        pass

    def end_iteration(self) -> None:
        pass

    def flush(self) -> None:
        pass


NO_CLOCK = _NoClock()
Clock = StageClock | _NoClock  # what a loop takes to time its stages
