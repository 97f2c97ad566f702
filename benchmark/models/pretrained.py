"""Where a config's pre-trained networks are cached, and which of a run's seeds has one of its
own: the cache key is a hash of the settings that change the network, and nothing else."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.splits import pool_exclusions
from scenecl.benchmark.data.synthetic.generate import GENERATOR_VERSION
from scenecl.benchmark.home import project_path


# -- cache key --------------------------------------------------------------------------------
def pretrain_key(cfg: Config) -> str:
    """Hash of the settings that change the pre-trained network, and nothing else."""
    d = cfg.to_dict()
    data = dict(d["data"])
    # adaptation-only settings and the cache location do not change the pool or the training
    for k in ("frame_step", "adapt_fraction", "cache_dir"):
        data.pop(k)
    data["scenes"] = pool_exclusions(cfg)  # the adaptation scenes only matter by exclusion
    model = dict(d["model"])
    model.pop("pretrained_checkpoint")
    pre = dict(d["pretrain"])
    for k in ("num_workers", "log_mlflow", "per_seed"):  # per_seed acts through pretrain.seed
        pre.pop(k)
    key = {"data": data, "model": model, "pretrain": pre}
    if data["source"] == "synthetic":

        synthetic = dict(d["synthetic"])
        # the adaptation scenes' settings leave the pool as it is; the generator's version not
        for k in ("shift", "revisit", "sequences_per_scene", "frames_per_sequence", "workers"):
            synthetic.pop(k)
        synthetic.pop("pose_error", None)  # in the config only when on (SyntheticConfig)
        key["synthetic"] = synthetic | {"generator_version": GENERATOR_VERSION}
        data.pop("root")  # the generator's settings fix the pool's content wherever it is
    blob = json.dumps(key, sort_keys=True).encode()
    return hashlib.sha256(blob).hexdigest()[:12]


def pretrain_dir(cfg: Config) -> Path:
    return project_path(cfg.data.cache_dir) / "pretrain" / pretrain_key(cfg)


def for_seed(cfg: Config, seed: int) -> Config:
    """``cfg`` as it pre-trains the network of the run's ``seed`` (``pretrain.per_seed``: seeded
    ``pretrain.seed + seed``; else every seed's is the same)."""
    if not cfg.pretrain.per_seed or seed == 0:
        return cfg
    pre = cfg.pretrain.model_copy(update={"seed": cfg.pretrain.seed + seed})
    return cfg.model_copy(update={"pretrain": pre})


def network_seeds(cfg: Config) -> list[int]:
    """The run's seeds that have a pre-trained network of their own (the first seed's is every
    seed's without ``pretrain.per_seed`` or with ``model.pretrained_checkpoint``)."""
    own = cfg.pretrain.per_seed and not cfg.model.pretrained_checkpoint
    return list(dict.fromkeys(cfg.seeds)) if own else cfg.seeds[:1]


def pretrained_path(cfg: Config, seed: int = 0) -> Path:
    """Where the pre-trained network of the run's ``seed`` is (or will be, once trained)."""
    if cfg.model.pretrained_checkpoint:
        return project_path(cfg.model.pretrained_checkpoint)
    return pretrain_dir(for_seed(cfg, seed)) / "model.pt"
