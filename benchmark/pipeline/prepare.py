"""What every job of a run needs before the first: the data, each scene's split and the
pre-trained networks; and the wall time of a run's stages."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.prepare import ensure_dataset
from scenecl.benchmark.data.splits import adaptation_split
from scenecl.benchmark.models.pretrained import network_seeds
from scenecl.benchmark.pipeline.online import check_chunk
from scenecl.benchmark.pipeline.pretraining import ensure_pretrained
from scenecl.benchmark.tracking.tracker import tracking_uri


def prepare_run(cfg: Config, seconds: dict[str, float] | None = None) -> list[Path]:
    """The data (generated if synthetic), every scene's split, the pre-trained networks (each
    trained if not cached; one per seed with ``pretrain.per_seed``). Returns their paths;
    ``seconds`` gets the wall time of ``data`` and ``pre-training``."""
    seconds = {} if seconds is None else seconds
    with timed(seconds, "data"):
        ensure_dataset(cfg)
        for scene in cfg.data.scenes:
            adapt, _ = adaptation_split(cfg, scene)
            check_chunk(cfg, scene, adapt)  # online: before any pre-training or job
    with timed(seconds, "pre-training"):
        # logged in the config's store, as the pre-training has always been
        uri = tracking_uri(cfg)
        return [ensure_pretrained(cfg, seed=s, tracking_uri=uri) for s in network_seeds(cfg)]


@contextlib.contextmanager
def timed(seconds: dict[str, float], stage: str) -> Iterator[None]:
    """Put the block's wall time in ``seconds[stage]`` (a stage of the run)."""
    start = time.perf_counter()
    try:
        yield
    finally:
        seconds[stage] = time.perf_counter() - start
