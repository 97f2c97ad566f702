"""``scenecl bench online``: the cost per frame of the online protocol's loop, predict +
integrate + adapt, against predict alone, and the frames per second that result.

Each strategy of ``online.strategies`` meets the stream of the config's first scene from the
pre-trained network, through the protocol's own code
(:func:`~scenecl.benchmark.pipeline.online.run_stream`, seeded as the run's job is), which times
each stage per frame (:data:`~scenecl.benchmark.pipeline.online.STAGES`). The baseline is
``frozen``'s stream of the same chunks: the predictions alone (no map, no adaptation). The
protocol is ``online`` whatever the config's; ``data.scenes=[scene0001]`` times another scene.

One untimed stream of each strategy first (numba compiles the map's fusion, oneDNN builds its
primitives, the allocator grows); then ``--repeats`` repeats, in each of which every strategy's
stream runs back to back with a baseline stream, the baseline first in even repeats and second
in odd ones. A strategy's figures are its best repeat's (background load only ever slows a
stream down; every repeat is in the JSON); its ratio is the median over repeats of its total
over its paired baseline's (the machine's speed drifts over minutes: 2x seen on a shared VM).
"""

from __future__ import annotations

import copy
import json
import os
import statistics
from pathlib import Path

from scenecl.benchmark.config import Config, load_config
from scenecl.benchmark.data.frames import FrameStore
from scenecl.benchmark.models.checkpoint import model_from_checkpoint
from scenecl.benchmark.pipeline.job import Job, JobEnv, pretrain_memory
from scenecl.benchmark.pipeline.online import STAGES, run_stream
from scenecl.benchmark.pipeline.prepare import prepare_run
from scenecl.benchmark.runtime.device import configure_threads, resolve_device, seed_everything
from scenecl.strategies.base import StrategyContext
from scenecl.strategies.registry import resolve, resolve_all

BASELINE = "frozen"  # predict alone
REPEATS = 2


class OnlineStreams:
    """Streams of one scene from the pre-trained network, one strategy at a time."""

    def __init__(self, cfg: Config):
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        pretrained = prepare_run(cfg)[0]  # the data, the split checks, the pre-trained network
        self.model, _ = model_from_checkpoint(pretrained, self.device, cfg.model,
                                              cfg.data.image_size)
        self.env = JobEnv(self.device, FrameStore(cfg))
        self.scene = cfg.data.scenes[0]
        self.frames = self.env.frames.scene(self.scene)
        self.memory, _ = pretrain_memory(cfg, self.env)

    def cost(self, strategy: str) -> dict[str, float]:
        """The per-frame ms of each stage of ``strategy``'s stream (as its job would run it)."""
        spec = resolve(strategy, "online.strategies")
        job = Job(strategy, self.scene, 1, self.cfg.seeds[0])
        seed_everything(job.seed_value)
        ctx = StrategyContext(cfg=self.cfg, device=self.device, seed=job.seed_value,
                              memory=self.memory if spec.needs_memory else None,
                              pretrain_data=self.memory,
                              source_state=self.model.state_dict())
        stream = run_stream(self.cfg, spec, copy.deepcopy(self.model), self.frames, ctx,
                            job.seed_value)
        return {k: stream.cost[k] for k in STAGES}


def per_frame(cost: dict[str, float]) -> dict[str, float]:
    """A stream's stages with their total and the frames per second it allows."""
    total = round(sum(cost[k] for k in STAGES), 2)
    return {**cost, "total_ms": total, "fps": round(1e3 / total, 1)}


def timed_pairs(streams: OnlineStreams, repeat: int, strategies: list[str],
                runs: dict[str, list[dict]], ratios: dict[str, list[float]]) -> None:
    """One repeat: each of ``strategies`` (the baseline aside) next to a baseline stream, the
    baseline first in even repeats and second in odd ones (a drift within the pair then
    cancels over repeats); the baseline alone when it is the only strategy."""
    for name in [s for s in strategies if s != BASELINE] or [BASELINE]:
        pair = list(dict.fromkeys((BASELINE, name)))
        costs = {}
        for n in pair if repeat % 2 == 0 else pair[::-1]:
            costs[n] = per_frame(streams.cost(n))
            runs[n].append(costs[n])
            print(f"  online repeat {repeat + 1}: {n:12s} {costs[n]['total_ms']:8.2f} ms/frame",
                  flush=True)
        ratios[name].append(costs[name]["total_ms"] / costs[BASELINE]["total_ms"])


def summarise(runs: dict[str, list[dict]], ratios: dict[str, list[float]]) -> dict[str, dict]:
    """Each strategy's best run (the least total) and its ratio to the baseline: the median of
    its repeats' ratios, each against the baseline stream it ran next to."""
    rows = {}
    for name, costs in runs.items():
        own = ratios.get(name) or [1.0]  # the baseline's: itself
        rows[name] = {**min(costs, key=lambda c: c["total_ms"]),
                      "ratio": round(statistics.median(own), 3),
                      "ratios": [round(r, 3) for r in own], "runs": costs}
    return rows


def run(args) -> int:
    # the online protocol whatever the config's (a preset may hold both protocols' settings)
    cfg = load_config(getattr(args, "config", None),
                      [*(getattr(args, "overrides", None) or []), "protocol=online"])
    strategies = list(resolve_all(cfg))
    repeats = max(1, getattr(args, "repeats", None) or REPEATS)
    threads = configure_threads()
    load_before = os.getloadavg()[0]
    streams = OnlineStreams(cfg)
    n = len(streams.frames.adapt)
    names = [BASELINE, *(s for s in strategies if s != BASELINE)]
    print(f"bench online: {streams.scene} ({n} frames, chunks of {cfg.online.chunk}), "
          f"{cfg.data.image_size[0]}x{cfg.data.image_size[1]}, device {streams.device}, "
          f"{threads} threads, {_repeats(repeats)} after a warm-up stream each", flush=True)
    for name in names:  # warm-up: one-off compilation and allocation, not timed
        streams.cost(name)
    runs: dict[str, list[dict]] = {name: [] for name in names}
    ratios: dict[str, list[float]] = {name: [] for name in names}
    for r in range(repeats):
        timed_pairs(streams, r, names, runs, ratios)
    result = {
        "config": cfg.name, "scene": streams.scene, "frames": n, "chunk": cfg.online.chunk,
        "steps": cfg.online.steps, "image_size": list(cfg.data.image_size),
        "device": str(streams.device), "threads": threads, "repeats": repeats,
        "baseline": BASELINE,
        "strategies": summarise(runs, ratios),
        "load_average_1min": [round(load_before, 2), round(os.getloadavg()[0], 2)],
    }
    _print_table(result)
    if getattr(args, "json", None):
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2))
        print(f"figures written to {args.json}")
    return 0


def _print_table(r: dict) -> None:
    print(f"\nms per frame, best of {_repeats(r['repeats'])}; ratio: the total over predict "
          f"alone ({r['baseline']}) run next to it, median of the repeats")
    print(f"  {'strategy':12s} {'predict':>8s} {'integrate':>10s} {'adapt':>8s} {'total':>8s} "
          f"{'fps':>8s} {'ratio':>7s}")
    for name, row in r["strategies"].items():
        print(f"  {name:12s} {row['predict_ms']:8.2f} {row['integrate_ms']:10.2f} "
              f"{row['adapt_ms']:8.2f} {row['total_ms']:8.2f} {row['fps']:8.1f} "
              f"{row['ratio']:6.2f}x")


def _repeats(n: int) -> str:
    return f"{n} repeat" + "s" * (n != 1)
