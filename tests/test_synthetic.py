"""The synthetic generator writes ScanNet's layout, and the ScanNet reader reads it back.

Uses the session-wide smoke dataset (``smoke_root`` in conftest.py, configs/smoke.yaml) and a
few single sequences generated into tmp paths.
"""

from __future__ import annotations

import csv
import hashlib
import json
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from scenecl.benchmark.config import ShiftConfig, load_config
from scenecl.benchmark.data.scannet import LABELS_TSV, ScanNetScene, read_label_map, scene_sequences
from scenecl.benchmark.data.synthetic.camera import _waypoints
from scenecl.benchmark.data.synthetic.generate import (
    generate_dataset,
    generate_scene,
    plan,
    sequences_of_scene,
)
from scenecl.benchmark.errors import BadFrameError, UserError
from scenecl.mapping.nyu40 import NUM_CLASSES, class_id


@pytest.fixture(scope="module")
def cfg():
    return load_config("configs/smoke.yaml").synthetic


def _tiny(cfg, **kw):
    base = dict(pretrain_rooms=2, pretrain_frames_per_room=5, adaptation_scenes=1,
                sequences_per_scene=1, frames_per_sequence=5, depth_size=(48, 64))
    base.update(kw)
    return cfg.model_copy(update=base)


def _hashes(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def test_layout_and_file_names(smoke_root, cfg):
    scans = smoke_root / "scans"
    expected = [j.name for j in plan(cfg)]
    assert sorted(p.name for p in scans.iterdir()) == sorted(expected)
    # adaptation scenes 0..N-1 with a varying number of sequences, pool from scene0010
    assert "scene0000_01" in expected and "scene0001_01" not in expected
    assert sequences_of_scene(cfg, 0) == 2 and sequences_of_scene(cfg, 1) == 1
    assert [n for n in expected if n >= "scene0010"] == [
        f"scene{10 + i:04d}_00" for i in range(cfg.pretrain_rooms)]
    for name in expected:
        d = scans / name
        n = cfg.frames_per_sequence if name < "scene0010" else cfg.pretrain_frames_per_room
        frames = [str(i) for i in range(n)]
        assert sorted(p.stem for p in (d / "color").glob("*.jpg")) == sorted(frames)
        for sub, ext in (("depth", ".png"), ("pose", ".txt"), ("label-filt", ".png")):
            assert sorted(p.name for p in (d / sub).iterdir()) == sorted(f + ext for f in frames)
        for f in ("intrinsic_color.txt", "intrinsic_depth.txt"):
            assert (d / "intrinsic" / f).is_file()
        assert (d / f"{name}.txt").read_text().startswith("axisAlignment")
    assert not (smoke_root / ".partial").exists()
    for f in (LABELS_TSV, "preview.png", "summary.json"):
        assert (smoke_root / f).is_file()


def test_dtypes_and_resolutions(smoke_root, cfg):
    h, w = cfg.depth_size
    s = cfg.color_scale
    d = smoke_root / "scans" / "scene0000_00"
    with Image.open(d / "color" / "0.jpg") as im:
        assert im.mode == "RGB" and im.size == (w * s, h * s)
    depth = np.asarray(Image.open(d / "depth" / "0.png"))
    label = np.asarray(Image.open(d / "label-filt" / "0.png"))
    assert depth.dtype == np.uint16 and depth.shape == (h, w)
    assert label.dtype == np.uint16 and label.shape == (h * s, w * s)
    assert 300 <= np.median(depth[depth > 0]) <= 6000  # millimetres of an indoor room
    kc = np.loadtxt(d / "intrinsic" / "intrinsic_color.txt")
    kd = np.loadtxt(d / "intrinsic" / "intrinsic_depth.txt")
    assert kc.shape == kd.shape == (4, 4) and not np.allclose(kc, kd)
    assert kc[0, 0] == pytest.approx(s * kd[0, 0]) and kc[1, 1] == pytest.approx(s * kd[1, 1])


def test_reads_back_through_scannet_reader(smoke_root, cfg):
    h, w = cfg.depth_size
    s = cfg.color_scale
    for scene in scene_sequences(smoke_root, "scene0000"):
        assert scene.color_size == (h * s, w * s) and scene.depth_size == (h, w)
        for name in scene.valid_frames()[:3]:
            f = scene.load(name)
            assert f.color.shape == (h * s, w * s, 3) and f.color.dtype == np.uint8
            assert f.depth.dtype == np.float32 and f.depth.shape == (h, w)
            assert f.depth.max() < 7.0
            assert f.label.dtype == np.uint8 and f.label.max() <= NUM_CLASSES
            assert np.isfinite(f.pose).all() and np.allclose(f.pose[3], [0, 0, 0, 1])
            assert np.allclose(f.pose[:3, :3] @ f.pose[:3, :3].T, np.eye(3), atol=1e-5)


def _reprojection_errors(scene: ScanNetScene, a: str, b: str, invert: bool = False):
    """Back-project frame a's depth, move it into frame b and compare with b's depth there
    (bilinear between b's four pixels where they lie on one surface). Errors in metres."""
    k = scene.intrinsic_depth
    da, db = scene.depth(a), scene.depth(b)
    pa, pb = scene.pose(a), scene.pose(b)
    if invert:  # the wrong convention (poses taken as world-to-camera)
        pa, pb = np.linalg.inv(pa), np.linalg.inv(pb)
    v, u = np.nonzero(da > 0)
    z = da[v, u]
    cam = np.stack([(u - k[0, 2]) / k[0, 0] * z, (v - k[1, 2]) / k[1, 1] * z, z])
    world = pa[:3, :3] @ cam + pa[:3, 3:4]
    inv = np.linalg.inv(pb)
    cb = inv[:3, :3] @ world + inv[:3, 3:4]
    ub = k[0, 0] * cb[0] / cb[2] + k[0, 2]
    vb = k[1, 1] * cb[1] / cb[2] + k[1, 2]
    h, w = db.shape
    ok = (cb[2] > 0.1) & (ub >= 0) & (ub < w - 1) & (vb >= 0) & (vb < h - 1)
    u0, v0 = np.floor(ub[ok]).astype(int), np.floor(vb[ok]).astype(int)
    fu, fv = ub[ok] - u0, vb[ok] - v0
    quad = np.stack([db[v0, u0], db[v0, u0 + 1], db[v0 + 1, u0], db[v0 + 1, u0 + 1]])
    wts = np.stack([(1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv])
    one_surface = (quad.min(0) > 0) & (quad.max(0) - quad.min(0) < 0.05)
    zb = (quad * wts).sum(0)
    return np.abs(cb[2][ok] - zb)[one_surface], ok.mean()


def test_pose_convention_with_clean_depth(tmp_path, cfg):
    generate_scene(tmp_path, "scene0000_00", cfg, noise=0.0, frames=8)
    scene = ScanNetScene(tmp_path / "scans" / "scene0000_00")
    frames = scene.valid_frames()
    a, b = frames[0], frames[4]
    err, overlap = _reprojection_errors(scene, a, b)
    assert overlap > 0.5  # consecutive frames overlap heavily
    assert np.median(err) < 0.001 and (err < 0.01).mean() > 0.95
    bad, _ = _reprojection_errors(scene, a, b, invert=True)
    assert len(bad) == 0 or (bad < 0.03).mean() < 0.5
    # clean depth: no holes on the walls, values are the true z in millimetres
    assert (scene.depth(a) > 0).mean() > 0.9


def test_label_mapping_through_tsv(smoke_root):
    with (smoke_root / LABELS_TSV).open() as f:
        rows = list(csv.DictReader(f, delimiter="\t"))
    assert {"id", "raw_category", "category", "count", "nyu40id", "nyu40class"} <= set(rows[0])
    chair_ids = [r["id"] for r in rows if r["nyu40id"] == str(class_id("chair"))]
    assert len(chair_ids) >= 2
    assert any(r["nyu40id"] == "0" for r in rows)
    lut = read_label_map(smoke_root / LABELS_TSV)
    present: set[int] = set()
    raw_differs = False
    for scene_dir in sorted((smoke_root / "scans").iterdir()):
        scene = ScanNetScene(scene_dir, label_map=lut)
        for name in scene.frames[::4]:
            raw = np.asarray(Image.open(scene.path("label-filt", name)))
            nyu = scene.label(name)
            assert np.array_equal(nyu, lut[raw])
            raw_differs |= bool((raw.astype(int) != nyu).any())
            present |= set(np.unique(nyu).tolist())
    assert raw_differs
    assert present <= set(range(NUM_CLASSES + 1))
    assert len(present - {0}) >= 12
    summary = json.loads((smoke_root / "summary.json").read_text())
    assert summary["classes_present"] >= 12


def test_invalid_poses_are_written_and_skipped(smoke_root):
    total = 0
    for scene_dir in sorted((smoke_root / "scans").iterdir()):
        scene = ScanNetScene(scene_dir)
        invalid = [n for n in scene.frames if not np.isfinite(
            np.loadtxt(scene.path("pose", n))).any()]
        for n in invalid:
            assert (np.loadtxt(scene.path("pose", n)) == -np.inf).all()
            assert scene.pose(n) is None
            assert scene.color(n).shape[2] == 3 and scene.depth(n).shape == scene.depth_size
            with pytest.raises(BadFrameError, match="invalid"):
                scene.load(n)
        assert set(scene.valid_frames()) == set(scene.frames) - set(invalid)
        total += len(invalid)
    assert total == json.loads((smoke_root / "summary.json").read_text())["invalid_pose_frames"]
    assert total > 0


def test_deterministic_whatever_the_threads(smoke_root, tmp_path, cfg):
    """Same seed, same bytes: two sequences again, ray cast on one thread instead of all."""
    for name in ("scene0001_00", "scene0011_00"):
        generate_scene(tmp_path, name, cfg, nthreads=1)
        assert _hashes(tmp_path / "scans" / name) == _hashes(smoke_root / "scans" / name)


def test_interrupted_generation_resumes(tmp_path, cfg):
    tiny = _tiny(cfg)
    first = generate_dataset(tiny, tmp_path, workers=2, progress=False)  # worker processes
    assert first["generated_sequences"] == first["sequences"] == 3
    before = _hashes(tmp_path / "scans")
    # a killed run: one sequence missing, another half-written in the temporary folder
    shutil.rmtree(tmp_path / "scans" / "scene0010_00")
    (tmp_path / ".partial" / "scene0010_00" / "color").mkdir(parents=True)
    (tmp_path / ".partial" / "scene0010_00" / "color" / "0.jpg").write_bytes(b"junk")
    again = generate_dataset(tiny, tmp_path, workers=1, progress=False)  # in this process
    assert again["generated_sequences"] == 1 and again["skipped_sequences"] == 2
    assert _hashes(tmp_path / "scans") == before  # same bytes, whichever process wrote them
    assert not (tmp_path / ".partial").exists()
    # output of an older generator version is redone; other settings are an error
    stats_file = tmp_path / "scans" / "scene0000_00" / "synthetic.json"
    stats = json.loads(stats_file.read_text())
    stats["generator"]["version"] -= 1
    stats_file.write_text(json.dumps(stats))
    assert generate_dataset(tiny, tmp_path, workers=1, progress=False)["generated_sequences"] == 1
    assert _hashes(tmp_path / "scans") == before
    with pytest.raises(UserError, match="not generated with these settings"):
        generate_dataset(_tiny(cfg, seed=1), tmp_path, workers=1, progress=False)


NO_SHIFT = dict.fromkeys(
    ("materials", "illumination", "view_dependent", "sensor", "viewpoint", "clutter"), 0.0)


def _frame(cfg, root, kind="adaptation", revisit=0.0, frame="2", **factors):
    c = _tiny(cfg, shift=ShiftConfig(**(NO_SHIFT | factors)), revisit=revisit)
    generate_scene(root, "scene0000_00", c, kind=kind, frames=8)
    folder = root / "scans" / "scene0000_00"
    return (np.asarray(Image.open(folder / "color" / f"{frame}.jpg")).astype(int),
            np.asarray(Image.open(folder / "label-filt" / f"{frame}.png")))


def test_no_shift_draws_adaptation_from_pretraining_style(tmp_path, cfg):
    pretrain = _frame(cfg, tmp_path / "p", kind="pretrain", materials=1.0)  # pool: never shifted
    same = _frame(cfg, tmp_path / "a0")
    assert np.array_equal(pretrain[0], same[0]) and np.array_equal(pretrain[1], same[1])


@pytest.mark.parametrize("factor, moves_geometry", [
    ("materials", False), ("illumination", False), ("view_dependent", False), ("sensor", False),
    ("viewpoint", True), ("clutter", True)])
def test_each_shift_factor_changes_the_images_and_only_its_own_part(tmp_path, cfg, factor,
                                                                   moves_geometry):
    """Appearance factors leave the labels as they are (the same random draws, the same room
    and path); viewpoint and clutter change what is seen."""
    base_color, base_label = _frame(cfg, tmp_path / "a0")
    color, label = _frame(cfg, tmp_path / "a1", **{factor: 1.0})
    assert np.abs(color - base_color).mean() > 2, factor
    assert np.array_equal(label, base_label) != moves_geometry


def test_revisit_walks_back_over_the_mapped_path(tmp_path, cfg):
    """With revisit, the last frames stand where earlier frames stood."""
    c = _tiny(cfg, shift=ShiftConfig(**NO_SHIFT), revisit=0.25)
    generate_scene(tmp_path, "scene0000_00", c, kind="adaptation", frames=40)
    scene = ScanNetScene(tmp_path / "scans" / "scene0000_00")
    poses = [scene.pose(str(i)) for i in range(40)]  # None: a frame with lost tracking
    pos = np.array([p[:3, 3] if p is not None else [np.nan] * 3 for p in poses])
    ok = np.isfinite(pos).all(1)
    look = np.array([p[:3, 2] if p is not None else [np.nan] * 3 for p in poses])
    out, back = np.flatnonzero(ok[:30]), np.flatnonzero(ok)[np.flatnonzero(ok) >= 32]
    dist = np.linalg.norm(pos[back][:, None] - pos[out][None], axis=2)
    nearest = out[dist.argmin(1)]
    assert dist.min(1).max() < 0.1  # every returning frame is within 10 cm of an outward one
    angle = np.degrees(np.arccos(np.clip((look[back] * look[nearest]).sum(1), -1, 1)))
    assert angle.max() < 45  # and looks about the same way: it sees what that frame mapped
    assert np.linalg.norm(pos[39] - pos[29]) > 0.2  # and it does move back


def test_a_walk_that_starts_in_a_pocket_starts_elsewhere():
    """Free-space pockets no step can leave (5 cm squares beside a 2.5 m strip) do not trap the
    camera's walk: it starts again elsewhere. A room like this once hung the generator."""
    dist = np.zeros((60, 60))  # clearance (m) per 5 cm cell: walls everywhere
    for i in range(3, 30, 6):
        for j in range(3, 57, 6):
            dist[i:i + 2, j:j + 2] = 1.0
    dist[40:44, 5:55] = 1.0
    pocket_starts = 0

    def hung(*_):
        raise TimeoutError("the walk did not leave a pocket")

    old = signal.signal(signal.SIGALRM, hung)
    try:
        for seed in range(20):
            cells = np.argwhere(dist >= 0.3)  # the start _waypoints draws first
            pocket_starts += cells[np.random.default_rng(seed).integers(len(cells))][0] < 30
            signal.alarm(10)
            way = _waypoints(dist, np.random.default_rng(seed), 3.0, 0.3)
            signal.alarm(0)
            assert (way[:, 0] > 2.0).all()  # on the strip, every waypoint
            assert np.linalg.norm(np.diff(way, axis=0), axis=1).sum() >= 3.0
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)
    assert pocket_starts >= 3  # the case under test did occur


def test_renamed_domain_shift_key_says_where_it_went():
    from scenecl.benchmark.errors import ConfigError

    with pytest.raises(ConfigError, match="synthetic.shift"):
        load_config("configs/smoke.yaml", ["synthetic.domain_shift=1.0"])


def test_cli_prints_summary(tmp_path, capsys):
    from scenecl.benchmark.cli import main

    rc = main(["generate", "--config", "configs/smoke.yaml", "--out", str(tmp_path),
               "synthetic.pretrain_rooms=2", "synthetic.adaptation_scenes=1",
               "synthetic.sequences_per_scene=1", "synthetic.frames_per_sequence=5",
               "synthetic.pretrain_frames_per_room=5", "synthetic.workers=1"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "3 sequences" in out and "15 frames" in out and "MiB" in out and "wall" in out
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["frames"] == 15 and summary["bytes"] > 0
    assert abs(sum(summary["class_pixel_frequency"].values()) - 1) < 1e-3


@pytest.fixture
def scene_copy(smoke_root, tmp_path):
    root = tmp_path / "data"
    shutil.copytree(smoke_root / "scans" / "scene0010_00", root / "scans" / "scene0010_00")
    shutil.copy(smoke_root / LABELS_TSV, root / LABELS_TSV)
    return ScanNetScene(root / "scans" / "scene0010_00")


def test_truncated_jpeg_names_the_file(scene_copy):
    path = scene_copy.path("color", "1")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(BadFrameError, match=str(path)):
        scene_copy.color("1")


def test_missing_depth_names_the_file(scene_copy):
    path = scene_copy.path("depth", "2")
    path.unlink()
    with pytest.raises(BadFrameError, match=str(path)):
        scene_copy.depth("2")
