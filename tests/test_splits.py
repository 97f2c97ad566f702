"""benchmark/data/splits.py: the per-sequence adaptation/test split, frame subsampling, the
scene-disjoint pre-training split and its checksummed manifest, on tiny ScanNet-layout folders
whose frame lists are known exactly."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from scenecl.benchmark.config import load_config
from scenecl.benchmark.data.splits import (
    FrameRef,
    adaptation_split,
    manifest_path,
    pretrain_split,
)
from scenecl.benchmark.errors import UserError

ADAPT_SCENES = ("scene0000", "scene0001")
PRETRAIN_SCENES = ("scene0002", "scene0003", "scene0004", "scene0005", "scene0006")


def write_sequence(root: Path, seq: str, names, invalid=()) -> Path:
    """A ScanNet-layout sequence ``<root>/scans/<seq>``: colour, depth, pose and intrinsics of
    the given frame names; the poses of ``invalid`` are all -inf, as ScanNet marks them."""
    d = root / "scans" / seq
    for sub in ("color", "depth", "pose", "intrinsic"):
        (d / sub).mkdir(parents=True, exist_ok=True)
    K = np.array([[4.0, 0, 2, 0], [0, 4, 2, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.savetxt(d / "intrinsic" / "intrinsic_color.txt", K)
    np.savetxt(d / "intrinsic" / "intrinsic_depth.txt", K)
    for n in names:
        n = str(n)
        Image.fromarray(np.zeros((4, 4, 3), np.uint8)).save(d / "color" / f"{n}.jpg")
        Image.fromarray(np.full((4, 4), 1000, np.uint16)).save(d / "depth" / f"{n}.png")
        pose = np.full((4, 4), -np.inf) if n in {str(i) for i in invalid} else np.eye(4)
        np.savetxt(d / "pose" / f"{n}.txt", pose)
    tsv = root / "scannetv2-labels.combined.tsv"
    if not tsv.is_file():
        tsv.write_text("id\tnyu40id\n1\t1\n")
    return d


def make_cfg(root: Path, cache: Path, *overrides: str):
    return load_config(
        None,
        [
            "data.source=scannet",  # written here in ScanNet's layout, not generated
            f"data.root={root}",
            f"data.cache_dir={cache}",
            f"data.scenes=[{', '.join(ADAPT_SCENES)}]",
            *overrides,
        ],
    )


def names(refs: list[FrameRef]) -> list[str]:
    return [r.name for r in refs]


def scenes_of(refs: list[FrameRef]) -> set[str]:
    return {r.sequence.rsplit("_", 1)[0] for r in refs}


@pytest.fixture
def pool(tmp_path):
    """Two adaptation scenes and five pre-training scenes of 1-2 sequences each (frame names
    ScanNet-like: unpadded integers, so lexicographic and numeric order differ)."""
    root = tmp_path / "data"
    write_sequence(root, "scene0000_00", range(0, 100, 5))  # 20 frames: 0, 5, ..., 95
    write_sequence(root, "scene0001_00", range(10))
    write_sequence(root, "scene0001_01", range(5))
    for k, sid in enumerate(PRETRAIN_SCENES):
        write_sequence(root, f"{sid}_00", range(6 + k))
        if k % 2:
            write_sequence(root, f"{sid}_01", range(3), invalid=[1])
    return root


# -- adaptation scenes --------------------------------------------------------------------------


def test_first_80_percent_adapt_last_20_percent_test_in_numeric_order(pool, tmp_path):
    cfg = make_cfg(pool, tmp_path / "cache")
    adapt, test = adaptation_split(cfg, "scene0000")
    every = [str(i) for i in range(0, 100, 5)]  # numeric order: "5" before "10"
    assert names(adapt) == every[:16] and names(test) == every[16:]
    assert {r.scene_dir for r in adapt + test} == {str(pool / "scans" / "scene0000_00")}
    assert {r.sequence for r in adapt} == {"scene0000_00"}


def test_each_sequence_is_split_on_its_own(pool, tmp_path):
    # scene0001: sequences of 10 and 5 frames → 8 + 4 adapt, 2 + 1 test (a pooled 80/20 of the
    # 15 frames would give 12 adapt frames all but two from the first sequence)
    adapt, test = adaptation_split(make_cfg(pool, tmp_path / "cache"), "scene0001")

    def by_seq(refs, seq):
        return [r.name for r in refs if r.sequence == seq]

    assert by_seq(adapt, "scene0001_00") == [str(i) for i in range(8)]
    assert by_seq(test, "scene0001_00") == ["8", "9"]
    assert by_seq(adapt, "scene0001_01") == ["0", "1", "2", "3"]
    assert by_seq(test, "scene0001_01") == ["4"]
    assert len(adapt) == 12 and len(test) == 3


def test_adapt_fraction_sets_the_cut(pool, tmp_path):
    cfg = make_cfg(pool, tmp_path / "cache", "data.adapt_fraction=0.5")
    adapt, test = adaptation_split(cfg, "scene0000")
    every = [str(i) for i in range(0, 100, 5)]
    assert names(adapt) == every[:10] and names(test) == every[10:]


def test_frame_step_subsamples_the_valid_frames_before_the_split(tmp_path):
    root = tmp_path / "data"
    # 22 frames, two with invalid poses: 20 valid ones, of which every 2nd is kept → 10 frames
    write_sequence(root, "scene0000_00", range(22), invalid=[1, 2])
    valid = [str(i) for i in range(22) if i not in (1, 2)]
    cfg = make_cfg(root, tmp_path / "cache", "data.frame_step=2")
    adapt, test = adaptation_split(cfg, "scene0000")
    kept = valid[::2]
    assert kept == ["0", "4", "6", "8", "10", "12", "14", "16", "18", "20"]
    assert names(adapt) == kept[:8] and names(test) == kept[8:]
    # step 3 of the 20 valid frames: 7 kept, round(5.6) = 6 adapt
    cfg = make_cfg(root, tmp_path / "c3", "data.frame_step=3")
    adapt, test = adaptation_split(cfg, "scene0000")
    assert names(adapt) == valid[::3][:6] and names(test) == valid[::3][6:]


def test_unknown_or_too_short_scenes_are_user_errors(pool, tmp_path):
    cfg = make_cfg(pool, tmp_path / "cache")
    with pytest.raises(UserError, match="no sequences scene0099_NN"):
        adaptation_split(cfg, "scene0099")
    write_sequence(pool, "scene0042_00", range(4), invalid=range(4))  # no valid pose at all
    with pytest.raises(UserError, match="scene0042 .* too few valid frames"):
        adaptation_split(cfg, "scene0042")
    write_sequence(pool, "scene0043_00", [7])  # one frame: it adapts, nothing is left to test
    with pytest.raises(UserError, match="scene0043 .* too few valid frames"):
        adaptation_split(cfg, "scene0043")


# -- pre-training pool --------------------------------------------------------------------------


def all_valid_frames(root: Path, scene_ids, step: int = 1) -> set[tuple[str, str]]:
    out = set()
    for sid in scene_ids:
        for d in sorted((root / "scans").glob(f"{sid}_*")):
            frames = sorted((p.stem for p in (d / "pose").glob("*.txt")), key=int)
            valid = [n for n in frames if np.isfinite(np.loadtxt(d / "pose" / f"{n}.txt")).all()]
            out |= {(str(d), n) for n in valid[::step]}
    return out


def test_pretraining_split_is_scene_disjoint_and_excludes_the_adaptation_scenes(pool, tmp_path):
    train, test = pretrain_split(make_cfg(pool, tmp_path / "cache"))
    train_scenes, test_scenes = scenes_of(train), scenes_of(test)
    assert not train_scenes & test_scenes
    assert train_scenes | test_scenes == set(PRETRAIN_SCENES)  # adaptation scenes left out
    assert len(test_scenes) == 1  # round(5 x 0.2)
    # every valid frame of the pool, once, on the side of its scene
    refs = [(r.scene_dir, r.name) for r in train + test]
    assert len(refs) == len(set(refs))
    assert set(refs) == all_valid_frames(pool, PRETRAIN_SCENES)
    train, test = pretrain_split(make_cfg(pool, tmp_path / "c2", "data.pretrain_test_fraction=0.4"))
    assert len(scenes_of(test)) == 2 and not scenes_of(train) & scenes_of(test)
    assert scenes_of(train) | scenes_of(test) == set(PRETRAIN_SCENES)


def test_generated_adaptation_scenes_never_pre_train(pool, tmp_path):
    # A run on a subset of the generated adaptation scenes must not pre-train on the shifted
    # scenes it leaves out: the generator's stats mark them (kind: adaptation).
    for seq, kind in (("scene0001_00", "adaptation"), ("scene0002_00", "adaptation"),
                      ("scene0003_00", "pretrain")):
        (pool / "scans" / seq / "synthetic.json").write_text(
            json.dumps({"generator": {"kind": kind}}))
    cfg = load_config(None, ["data.source=scannet", f"data.root={pool}",
                             f"data.cache_dir={tmp_path / 'c'}", "data.scenes=[scene0000]"])
    train, test = pretrain_split(cfg)
    assert scenes_of(train) | scenes_of(test) == set(PRETRAIN_SCENES) - {"scene0002"}


def test_pretraining_frame_step_cap_and_scene_range(pool, tmp_path):
    full, _ = pretrain_split(make_cfg(pool, tmp_path / "c1"))
    train, test = pretrain_split(make_cfg(pool, tmp_path / "c2", "data.pretrain_frame_step=2"))
    refs = {(r.scene_dir, r.name) for r in train + test}
    assert refs == all_valid_frames(pool, PRETRAIN_SCENES, step=2)
    capped, _ = pretrain_split(make_cfg(pool, tmp_path / "c3", "data.pretrain_max_frames=5"))
    assert len(capped) == 5 and len(full) > 5
    assert set(capped) <= set(full)
    assert [full.index(r) for r in capped] == sorted(full.index(r) for r in capped)  # order kept
    train, test = pretrain_split(
        make_cfg(pool, tmp_path / "c4", "data.pretrain_scene_range=[3, 5]")
    )  # fmt: skip
    assert scenes_of(train) | scenes_of(test) == {"scene0003", "scene0004", "scene0005"}
    with pytest.raises(UserError, match="at least 2 pre-training scenes"):
        pretrain_split(make_cfg(pool, tmp_path / "c5", "data.pretrain_scene_range=[6, 9]"))


def test_the_split_is_deterministic(pool, tmp_path):
    # two fresh computations (different caches, so no shared manifest) agree frame by frame
    a = pretrain_split(make_cfg(pool, tmp_path / "c1"))
    b = pretrain_split(make_cfg(pool, tmp_path / "c2"))
    assert a == b
    assert manifest_path(make_cfg(pool, tmp_path / "c1")) != manifest_path(
        make_cfg(pool, tmp_path / "c2")
    )  # fmt: skip


# -- the manifest -------------------------------------------------------------------------------


def test_manifest_is_written_with_its_checksum_and_reused(pool, tmp_path):
    cfg = make_cfg(pool, tmp_path / "cache")
    path = manifest_path(cfg)
    assert not path.exists()
    train, test = pretrain_split(cfg)
    assert path.is_file() and path.parent == tmp_path / "cache" / "splits"
    m = json.loads(path.read_text())
    assert m["train"] == [[r.scene_dir, r.name] for r in train]
    assert m["test"] == [[r.scene_dir, r.name] for r in test]
    assert m["checksum"] == hashlib.sha256(json.dumps([m["train"], m["test"]]).encode()).hexdigest()
    assert set(m["train_scenes"]) == scenes_of(train) and set(m["test_scenes"]) == scenes_of(test)
    assert m["root"] == str(pool)
    # the same config (a new, equal object) finds the same manifest, unchanged
    text = path.read_text()
    again = make_cfg(pool, tmp_path / "cache")
    assert manifest_path(again) == path
    assert pretrain_split(again) == (train, test)
    assert path.read_text() == text
    # later runs read the manifest, not the folders: removing a scene does not change the split
    test_dir = Path(test[0].scene_dir)
    for f in sorted(test_dir.rglob("*"), reverse=True):
        f.unlink() if f.is_file() else f.rmdir()
    test_dir.rmdir()
    assert pretrain_split(make_cfg(pool, tmp_path / "cache")) == (train, test)


@pytest.mark.parametrize(
    "override",
    ["data.pretrain_test_fraction=0.4", "data.pretrain_frame_step=2", "data.pretrain_max_frames=9"],
)
def test_manifest_changes_with_the_data_config(pool, tmp_path, override):
    base = make_cfg(pool, tmp_path / "cache")
    other = make_cfg(pool, tmp_path / "cache", override)
    assert manifest_path(other) != manifest_path(base)
    a, b = pretrain_split(base), pretrain_split(other)
    assert a != b
    ma, mb = (json.loads(manifest_path(c).read_text()) for c in (base, other))
    assert ma["checksum"] != mb["checksum"]
    assert sorted((tmp_path / "cache" / "splits").glob("*.json")) == sorted(
        [manifest_path(base), manifest_path(other)]
    )  # fmt: skip


@pytest.mark.parametrize("tamper", ["drop a frame", "move a frame", "edit the checksum"])
def test_a_tampered_manifest_is_detected(pool, tmp_path, tamper):
    cfg = make_cfg(pool, tmp_path / "cache")
    pretrain_split(cfg)
    path = manifest_path(cfg)
    m = json.loads(path.read_text())
    if tamper == "drop a frame":
        m["train"].pop()
    elif tamper == "move a frame":
        m["test"].append(m["train"].pop(0))
    else:
        m["checksum"] = "0" * 64
    path.write_text(json.dumps(m))
    with pytest.raises(UserError, match="fails its checksum; delete it to rebuild"):
        pretrain_split(cfg)
    path.unlink()  # as the message says: deleting it rebuilds it
    assert pretrain_split(cfg)[0] and path.is_file()


def test_subset_runs_of_the_generated_scenes_share_the_pool_manifest():
    # the generated adaptation scenes are never in the pool: leaving some out changes nothing
    base = load_config("configs/smoke.yaml")
    subset = load_config("configs/smoke.yaml", ["data.scenes=[scene0001]"])
    assert manifest_path(subset) == manifest_path(base)
    adapt_on_a_pool_room = load_config("configs/smoke.yaml", ["data.scenes=[scene0000,scene0010]"])
    assert manifest_path(adapt_on_a_pool_room) != manifest_path(base)
    on_scannet = ["data.source=scannet"]  # there every adaptation scene leaves the pool
    scannet = load_config("configs/smoke.yaml", on_scannet)
    scannet_subset = load_config("configs/smoke.yaml", [*on_scannet, "data.scenes=[scene0001]"])
    assert manifest_path(scannet_subset) != manifest_path(scannet)
