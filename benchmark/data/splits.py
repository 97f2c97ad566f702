"""Train/test splits.

- Adaptation scenes: per sequence, the first ``adapt_fraction`` of the (subsampled, valid-pose)
  frames adapt, the rest test on novel views of the same scene.
- Pre-training pool: scene-disjoint train/test split of the other scenes, written once as a
  manifest with a checksum, so every run (and every user) trains and tests on the same frames.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from scenecl.benchmark.config import Config
from scenecl.benchmark.data.reader import RGBDSequence, open_reader, sequences_of
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.files import write_json_atomic
from scenecl.benchmark.home import project_path

log = logging.getLogger(__name__)


@dataclass(frozen=True, order=True)
class FrameRef:
    """A frame of a sequence: ``scene_dir`` is the sequence's :attr:`RGBDSequence.id` (the
    built-in readers: its folder ``<root>/scans/<scene>_NN``)."""

    scene_dir: str
    name: str

    @property
    def sequence(self) -> str:
        return Path(self.scene_dir).name


def split_sequence(scene: RGBDSequence, step: int, adapt_fraction: float):
    """(adapt, test) FrameRefs of one sequence: every ``step``-th valid frame, split in time."""
    frames = scene.valid_frames()[::step]
    cut = int(round(len(frames) * adapt_fraction))
    refs = [FrameRef(scene.id, n) for n in frames]
    return refs[:cut], refs[cut:]


def adaptation_split(cfg: Config, scene: str) -> tuple[list[FrameRef], list[FrameRef]]:
    """Adaptation and test frames of a scene id (all of its sequences)."""
    adapt: list[FrameRef] = []
    test: list[FrameRef] = []
    for seq in sequences_of(open_reader(cfg), scene, cfg.data.source):
        a, t = split_sequence(seq, cfg.data.frame_step, cfg.data.adapt_fraction)
        adapt += a
        test += t
    if not adapt or not test:
        raise UserError(f"scene {scene} under {project_path(cfg.data.root)} has too few valid "
                        "frames to split")
    return adapt, test


def pretrain_scene_ids(cfg: Config) -> list[str]:
    d = cfg.data
    if d.pretrain_scenes != "rest":
        return list(d.pretrain_scenes)
    reader = open_reader(cfg)
    ids = [s for s in reader.pool_scenes()
           if s not in set(d.scenes) and not reader.adaptation_only(s)]
    if d.pretrain_scene_range is not None:
        lo, hi = d.pretrain_scene_range
        ids = [s for s in ids if s[5:].isdigit() and lo <= int(s[5:]) <= hi]
    if len(ids) < 2:
        raise UserError(
            f"need at least 2 pre-training scenes in {project_path(d.root)} besides the "
            f"adaptation scenes {d.scenes}; found {ids}"
        )
    return ids


def _checksum(train: list, test: list) -> str:
    return hashlib.sha256(json.dumps([train, test]).encode()).hexdigest()


def pool_exclusions(cfg: Config) -> list[str]:
    """The adaptation scenes whose leaving changes the pre-training pool: with
    ``pretrain_scenes: rest`` each of ``data.scenes``, except those the reader never
    pre-trains on (:meth:`SceneReader.adaptation_only`: the synthetic benchmark's generated
    adaptation scenes). Runs on a subset of those share the default's pool, manifest and
    pre-trained network."""
    d = cfg.data
    if d.pretrain_scenes != "rest":
        return []
    reader = open_reader(cfg)
    return [s for s in d.scenes if not reader.adaptation_only(s)]


SPLIT_VERSION = 2  # 2: the generated adaptation scenes never in the pool; keyed by the pool


def manifest_path(cfg: Config) -> Path:
    data = cfg.to_dict()["data"] | {"scenes": pool_exclusions(cfg)}
    blob = json.dumps([SPLIT_VERSION, data], sort_keys=True).encode()
    key = hashlib.sha256(blob).hexdigest()[:12]
    return project_path(cfg.data.cache_dir) / "splits" / f"pretrain-{key}.json"


def _refs(rows: list[list[str]]) -> list[FrameRef]:
    return [FrameRef(str(project_path(scene_dir)), name) for scene_dir, name in rows]


def pretrain_split(cfg: Config, seed: int = 0) -> tuple[list[FrameRef], list[FrameRef]]:
    """Scene-disjoint (train, test) frames of the pre-training pool, via a checksummed manifest."""
    path = manifest_path(cfg)
    if path.is_file():
        m = json.loads(path.read_text())
        if m.get("checksum") != _checksum(m["train"], m["test"]):
            raise UserError(f"split manifest {path} fails its checksum; delete it to rebuild")
        # a manifest written while paths resolved against the current folder has relative ones
        return _refs(m["train"]), _refs(m["test"])

    ids = pretrain_scene_ids(cfg)
    rng = np.random.default_rng(seed)
    order = [ids[i] for i in rng.permutation(len(ids))]
    n_test = max(1, int(round(len(ids) * cfg.data.pretrain_test_fraction)))
    test_ids = set(order[:n_test])
    train: list[list[str]] = []
    test: list[list[str]] = []
    reader = open_reader(cfg)
    for sid in ids:
        for seq in sequences_of(reader, sid, cfg.data.source):
            refs = [[seq.id, n] for n in seq.valid_frames()[:: cfg.data.pretrain_frame_step]]
            (test if sid in test_ids else train).extend(refs)
    cap = cfg.data.pretrain_max_frames
    if cap is not None and len(train) > cap:
        keep = np.sort(rng.choice(len(train), cap, replace=False))
        train = [train[i] for i in keep]
    manifest = {
        "root": str(project_path(cfg.data.root)),
        "train_scenes": sorted(set(ids) - test_ids),
        "test_scenes": sorted(test_ids),
        "train": train,
        "test": test,
        "checksum": _checksum(train, test),
    }
    write_json_atomic(path, manifest)
    log.info("pre-training split: %d train / %d test frames -> %s", len(train), len(test), path)
    return [FrameRef(*r) for r in train], [FrameRef(*r) for r in test]
